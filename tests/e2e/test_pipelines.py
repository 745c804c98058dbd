"""Table I's generators as factory pipelines: real coordinator, real worker processes over zenoh
on loopback, real MCAP files. Any number of workers and a killed worker give the same dataset."""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
from factory_helpers import dataset, factory, free_endpoint, last_json, spawn_worker, wait_for, write_config

from factory.coordinator import Coordinator
from factory.errors import ConfigError
from factory.pipelines.generate import make_pipeline
from factory.scene.load import load_config
from factory.store.dataset import read_views
from factory.store.reader import iter_messages, read_metadata

pytestmark = pytest.mark.slow
PIPELINES = ("physics", "physics_light", "uniform", "test_distribution")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A small config, a reference run with 6D poses (synthetic labels carry them), and every
    pipeline made once with one worker: the datasets the other runs must equal."""
    tmp = tmp_path_factory.mktemp("pipes")
    cfg = write_config(tmp, "small", 3)
    ref_cfg = write_config(tmp, "poses", 4, seed=77)
    factory("up", "--config", str(ref_cfg), "--workers", "1", "--out", str(tmp / "ref"))
    reference = tmp / "ref" / "poses"
    one = {}
    for p in PIPELINES:
        out = last_json(factory("up", "--config", str(cfg), "--pipeline", p, "--reference", str(reference),
                                "--workers", "1", "--out", str(tmp / "one")).stdout)
        assert out["failures"] == 0 and out["run"] == f"small-{p}"
        one[p] = dataset(tmp / "one" / f"small-{p}")
    return {"tmp": tmp, "cfg": cfg, "reference": reference, "one": one}


@pytest.mark.parametrize("pipeline", PIPELINES)
def test_two_workers_write_the_same_training_set(setup, tmp_path, pipeline):
    out = last_json(factory("up", "--config", str(setup["cfg"]), "--pipeline", pipeline, "--reference", str(setup["reference"]),
                            "--workers", "2", "--out", str(tmp_path)).stdout)
    assert out["images"] == 6 and out["failures"] == 0
    got = dataset(tmp_path / f"small-{pipeline}")
    assert got == setup["one"][pipeline]  # byte-identical labels, RGB, depth and masks
    assert read_metadata(tmp_path / f"small-{pipeline}")["physim.run"]["generator"] == pipeline


@pytest.mark.parametrize("pipeline", ("uniform", "test_distribution"))
def test_a_killed_worker_changes_nothing(setup, tmp_path, pipeline):
    cfg, pipe = make_pipeline(load_config(setup["cfg"]), pipeline, reference_run=setup["reference"])
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path, listen=[endpoint], lease_s=30.0, pipeline=pipe) as coord:
        victim = spawn_worker(endpoint, "victim")
        wait_for(lambda: [r for r in (coord.table.get(f"{k}-{i:06d}") for k in ("simulate", "render") for i in range(3))
                          if r is not None and r.state == "leased" and r.worker == "victim"], 60, "a job leased by victim", poll_s=0.002)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        helper = spawn_worker(endpoint, "helper")
        assert coord.wait(timeout_s=180)
        helper.wait(timeout=30)
    assert dataset(tmp_path / cfg.name) == setup["one"][pipeline]


def test_generators_differ_as_designed(setup):
    tmp = setup["tmp"] / "one"
    physics = read_views(tmp / "small-physics")
    lit = read_views(tmp / "small-physics_light")
    uniform = read_views(tmp / "small-uniform")
    # the same piles; one light for physics, a light per image for physics_light
    assert [m.data for m in iter_messages(tmp / "small-physics", {"/scene_state"})] == \
        [m.data for m in iter_messages(tmp / "small-physics_light", {"/scene_state"})]
    assert len({v.labels.lighting.temperature_k for v in physics.values()}) == 1
    assert len({v.labels.lighting.temperature_k for v in lit.values()}) == len(lit)
    # uniform: pasted renders, no physics, labels from the pasted masks
    assert {v.labels.renderer for v in uniform.values()} == {"paste"}
    assert not list(iter_messages(tmp / "small-uniform", {"/scene_state"}))
    for v in uniform.values():
        mask = np.frombuffer(v.mask, "<u2").reshape(v.labels.height, v.labels.width)
        for o in v.labels.objects:
            assert (mask == o.instance_id).sum() == o.px_count_visib > 0
            ys, xs = np.nonzero(mask == o.instance_id)
            assert (o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2) == \
                (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)


def test_test_distribution_meets_reference_poses(setup):
    """Solved cameras put settled objects at the reference object-in-camera poses: every scene
    has solved cameras and objects matching a reference (15 deg / 5 cm), and the labels' poses agree."""
    from factory.geometry.reference import matches_reference
    from factory.pipelines.generate import load_reference_poses

    refs = load_reference_poses(setup["reference"])
    folder = setup["tmp"] / "one" / "small-test_distribution"
    states = [m.message for m in iter_messages(folder, {"/scene_state"})]
    assert len(states) == 3 and all(s.solved_cameras > 0 and s.reference_matches > 0 for s in states)
    matched = 0
    for v in read_views(folder).values():
        for o in v.labels.objects:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = np.asarray(o.R_cam_obj).reshape(3, 3), np.asarray(o.t_cam_obj_mm) / 1000
            matched += matches_reference(T, refs[o.class_name])
    assert matched >= sum(s.solved_cameras for s in states)  # each solved camera sees its object at a reference pose
    physics = [m.message for m in iter_messages(setup["tmp"] / "one" / "small-physics", {"/scene_state"})]
    assert sum(s.reference_matches for s in physics) == 0  # the plain rig carries no solved cameras


def test_bad_pipeline_input_fails_before_any_job(setup, tmp_path):
    cfg = load_config(setup["cfg"])
    with pytest.raises(ConfigError, match="--reference"):
        make_pipeline(cfg, "test_distribution")
    with pytest.raises(ConfigError, match="no 6D object poses|no such|shard"):
        empty = tmp_path / "empty"
        empty.mkdir()
        make_pipeline(cfg, "test_distribution", reference_run=empty)
    proc = factory("up", "--config", str(setup["cfg"]), "--pipeline", "test_distribution", "--out", str(tmp_path / "x"), check=False)
    assert proc.returncode != 0 and "--reference" in proc.stdout + proc.stderr
    assert not Path(tmp_path / "x").exists() or not list(Path(tmp_path / "x").rglob("jobs.sqlite"))
