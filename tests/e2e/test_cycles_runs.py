"""Factory runs drawn with the cycles backend: worker processes with real Blender, a real zenoh
coordinator on loopback, real MCAP. One worker and several give the same bytes; a worker whose
host has no Blender takes none of the render jobs, fails none, and says why by name."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import ROOT
from factory_helpers import dataset, env, factory, free_endpoint, last_json, spawn_worker, wait_for

from factory.coordinator import Coordinator
from factory.pipelines.generate import GeneratePipeline
from factory.scene.load import load_config

pytestmark = pytest.mark.slow

CYCLES_CONFIG = """
name = "cyc"
seed = 5
num_scenes = 3
[[objects]]
builtin = "duck"
[[objects]]
builtin = "mug"
[[objects]]
builtin = "lego"
[surface]
kind = "table"
size = [0.35, 0.35, 0.05]
[camera]
fx = 90.0
fy = 90.0
cx = 47.5
cy = 35.5
width = 96
height = 72
[cameras]
look_at = [{ eye = [0.45, 0.0, 0.45], target = [0, 0, 0] }, { eye = [0.0, -0.45, 0.45], target = [0, 0, 0] }]
[scene]
objects = [2, 3]
[lighting]
enabled = true
[render]
backend = "cycles"
cycles_samples = 4
textures = true
texture_pool = 4
"""


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):  # type: ignore[no-untyped-def]
    """The run made by one worker: what any other number of workers must make."""
    tmp = tmp_path_factory.mktemp("cycles-one")
    (tmp / "cyc.toml").write_text(CYCLES_CONFIG)
    out = last_json(factory("up", "--config", str(tmp / "cyc.toml"), "--workers", "1", "--out", str(tmp / "runs")).stdout)
    assert out["images"] == 6 and out["failures"] == 0
    return dataset(tmp / "runs" / "cyc")


def test_a_worker_without_blender_leaves_cycles_jobs_to_one_that_has_it(tmp_path, one_worker) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / "cyc.toml").write_text(CYCLES_CONFIG)
    cfg = load_config(tmp_path / "cyc.toml")
    endpoint = free_endpoint()
    blind_env = {**env(str(ROOT / "tests" / "e2e")), "PHYSIM_BLENDER_PYTHON": str(tmp_path / "no-blender" / "python")}
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], lease_s=30.0, pipeline=GeneratePipeline(cfg)) as coord:
        blind = subprocess.Popen([sys.executable, "-m", "factory.cli", "worker", "--connect", endpoint, "--id", "blind",
                                  "--exit-when-done", "--kinds", "simulate,render"], cwd=ROOT, env=blind_env,
                                 stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        helpers: list[subprocess.Popen] = []
        try:
            # it settles every scene and draws none: the render jobs wait, none failed, status says why
            wait_for(lambda: coord.table.counts().get("render", {}).get("queued", 0) == 3, 120, "three render jobs queued")
            st = wait_for(lambda: (s := coord.status())["unserved_backends"] == ["cycles"] and s, 30, "status naming cycles")
            assert st["counts"]["simulate"].get("done") == 3 and st["failed"] == 0 and blind.poll() is None
            assert "render" in st["workers"]["blind"]
            helpers += [spawn_worker(endpoint, f"seeing-{i}", "--kinds", "render") for i in range(2)]
            assert coord.wait(timeout_s=180)
            for h in helpers:
                h.wait(timeout=60)
            blind.wait(timeout=60)
        finally:
            for p in [blind, *helpers]:
                if p.poll() is None:
                    p.kill()
                    p.wait()
        assert coord.status()["failed"] == 0
    said = blind.stderr.read().decode() if blind.stderr else ""
    assert "renders with cycles, which this worker cannot run" in said and "PHYSIM_BLENDER_PYTHON=" in said, said[-2000:]
    assert "no worker here renders with cycles" in said
    # two workers with Blender (after one without) made the one-worker run's bytes
    assert dataset(tmp_path / "runs" / "cyc") == one_worker


def test_up_refuses_a_cycles_run_its_workers_cannot_draw(tmp_path) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / "cyc.toml").write_text(CYCLES_CONFIG)
    proc = subprocess.run([sys.executable, "-m", "factory.cli", "up", "--config", str(tmp_path / "cyc.toml"), "--workers", "1",
                           "--out", str(tmp_path / "runs")], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**env(), "PHYSIM_BLENDER_PYTHON": os.devnull})
    assert proc.returncode != 0
    assert 'render.backend = "cycles", and no local worker can render with cycles' in proc.stderr + proc.stdout
    assert not (tmp_path / "runs" / "cyc").exists()  # refused before the run's folder and jobs were made
