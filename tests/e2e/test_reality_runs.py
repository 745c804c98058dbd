"""The `reality` generator as a factory run: real coordinator, real worker processes over zenoh on
loopback, real pybullet, real MCAP. The captures of the physics piles look different and keep
the exact ground truth; a re-run (with more workers) is byte-identical."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from factory_helpers import dataset, free_endpoint, spawn_worker, write_config

from factory.coordinator import Coordinator
from factory.pipelines.generate import make_pipeline
from factory.scene.load import load_config
from factory.store.dataset import read_views
from factory.store.messages import decode_rgb, decode_u16
from factory.store.reader import iter_messages, read_metadata

pytestmark = pytest.mark.slow


def run_generator(config: Path, generator: str, out: Path, workers: int = 1) -> Path:
    cfg, pipe = make_pipeline(load_config(config), generator)
    endpoint = free_endpoint()
    with Coordinator(cfg, out, listen=[endpoint], lease_s=30.0, pipeline=pipe) as coord:
        procs = [spawn_worker(endpoint, f"{generator}-{i}") for i in range(workers)]
        assert coord.wait(timeout_s=120), f"the {generator} run did not finish"
        for p in procs:
            p.wait(timeout=30)
    return out / cfg.name


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reality")
    config = write_config(tmp, "small", 2, lighting=False)
    return {"physics": run_generator(config, "physics", tmp / "a"), "reality": run_generator(config, "reality", tmp / "a"),
            "again": run_generator(config, "reality", tmp / "b", workers=2)}


def test_captures_keep_the_ground_truth_and_change_the_appearance(runs):
    physics, reality = runs["physics"], runs["reality"]
    assert reality.name == "small-reality" and read_metadata(reality)["physim.run"]["generator"] == "reality"
    # the same settled piles
    states = [m.data for m in iter_messages(physics, {"/scene_state"})]
    assert len(states) == 2 and states == [m.data for m in iter_messages(reality, {"/scene_state"})]
    synth, real = read_views(physics), read_views(reality)
    assert sorted(synth) == sorted(real) and len(real) == 4
    for key, s in synth.items():
        r = real[key]
        assert r.labels.source == "reality" and s.labels.source == "synthetic"
        assert r.labels.renderer == "tiny"  # RGB by TinyRenderer's lighting model (physics: EGL where it loads)
        assert list(r.labels.T_world_cam) == list(s.labels.T_world_cam) and list(r.labels.K) == list(s.labels.K)
        # exact labels: poses, amodal and visible boxes, visibility, pixel counts
        assert [o.SerializeToString() for o in r.labels.objects] == [o.SerializeToString() for o in s.labels.objects]
        assert len(r.labels.objects) >= 2 and r.mask == s.mask
        w, h = r.labels.width, r.labels.height
        rgb_s, rgb_r = decode_rgb(s.rgb_png).astype(float), decode_rgb(r.rgb_png).astype(float)
        assert np.abs(rgb_r - rgb_s).mean() > 10.0
        depth_s, depth_r, mask = decode_u16(s.depth_mm, w, h), decode_u16(r.depth_mm, w, h), decode_u16(r.mask, w, h)
        kept = (depth_r > 0) & (depth_s > 0)
        assert not np.array_equal(depth_r, depth_s) and np.abs(depth_r[kept].astype(float) - depth_s[kept]).max() < 30
        lost = (depth_r == 0) & (depth_s > 0)
        assert 0 < lost.sum() < 0.2 * (depth_s > 0).sum()  # dropouts at depth edges only
        assert lost[mask > 0].any()  # objects lose depth along their outlines


def test_a_second_reality_run_is_byte_identical(runs):
    assert dataset(runs["again"]) == dataset(runs["reality"])
