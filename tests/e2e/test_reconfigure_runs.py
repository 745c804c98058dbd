"""`--pipeline reconfigure`: one pile, re-arranged by the simulated arm between captures; each
capture is rendered with the reality gap from the arm's hand-camera poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from factory_helpers import factory, last_json

from factory.pipelines.generate import generator_config
from factory.scene.load import load_config
from factory.store.dataset import read_views
from factory.store.reader import iter_messages
from schemas import physim_pb2 as pbm


def _config(folder: Path) -> Path:
    text = (ROOT / "examples" / "tabletop.toml").read_text()
    text = text.replace("num_scenes = 8", "num_scenes = 3")
    text = text.replace("objects = [4, 6]", "objects = [4, 4]").replace("drop_region_m = [0.22, 0.22]", "drop_region_m = [0.4, 0.4]")
    p = folder / "tabletop.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    root = tmp_path_factory.mktemp("reconfigure")
    cfg = _config(root)
    proc = factory("up", "--config", str(cfg), "--pipeline", "reconfigure", "--workers", "2", "--out", str(root / "runs"), timeout=600)
    return cfg, root / "runs" / "tabletop-reconfigure", last_json(proc.stdout)


def _poses(s: pbm.SceneState) -> dict[int, np.ndarray]:
    return {o.instance_id: np.asarray(o.T_world_obj).reshape(4, 4) for o in s.objects}


def test_each_capture_moves_exactly_one_object(run: tuple[Path, Path, dict]) -> None:
    _, folder, summary = run
    assert summary["failures"] == 0 and summary["scenes"] == 3
    states = {m.message.scene_index: m.message for m in iter_messages(folder, {"/scene_state"})}
    assert sorted(states) == [0, 1, 2] and states[0].moved_instance_id == 0
    for k in (1, 2):
        before, after = _poses(states[k - 1]), _poses(states[k])
        assert sorted(before) == sorted(after)
        moved = {i for i in before if np.linalg.norm(after[i][:3, 3] - before[i][:3, 3]) > 0.03}
        still = {i for i in before if np.linalg.norm(after[i][:3, 3] - before[i][:3, 3]) < 0.005}
        assert moved == {states[k].moved_instance_id} and len(still) == len(before) - 1


def test_captures_come_from_the_arm_cameras_with_the_reality_gap(run: tuple[Path, Path, dict]) -> None:
    cfg_path, folder, _ = run
    cfg = load_config(cfg_path)
    rig = cfg.camera_poses()
    views = read_views(folder)
    assert len(views) == 3 * len(rig)
    for (scene, view), v in views.items():
        T = np.asarray(v.labels.T_world_cam).reshape(4, 4)
        assert v.labels.source == "reality"
        if scene == 0:
            np.testing.assert_allclose(T, rig[view], atol=1e-9)
        else:
            assert min(np.linalg.norm(T[:3, 3] - R[:3, 3]) for R in rig) > 0.01  # a hand camera, not the fixed rig
        assert sum(o.px_count_visib > 0 for o in v.labels.objects) >= 1


def test_the_stored_scene_is_what_the_arm_makes_of_the_one_before(run: tuple[Path, Path, dict]) -> None:
    from factory.backends.physics.arm.reconfigure import reconfigure

    cfg_path, folder, _ = run
    cfg = generator_config(load_config(cfg_path), "reconfigure")
    states = {s.scene_index: s for s in (pbm.SceneState.FromString(m.data) for m in iter_messages(folder, {"/scene_state"}, decode=False))}
    again = reconfigure(cfg, states[0], 1, cfg.seed, n_views=len(cfg.cameras))
    assert again.moved_instance_id == states[1].moved_instance_id
    for o, p in zip(again.scene.objects, states[1].objects):
        assert list(o.T_world_obj) == list(p.T_world_obj)
