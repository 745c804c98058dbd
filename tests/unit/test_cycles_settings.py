"""The cycles backend's settings, lights and capability, without Blender: TOML parsing with clear
errors, the lights made from a lighting sample, the interpreter check, and the claim service
handing a cycles run's render jobs only to a worker that says it renders with cycles."""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from conftest import table_config

from factory.backends.blender import ENV, BlenderProcess, BlenderUnavailable, cycles_unavailable
from factory.backends.render.cycles import KEY_DISTANCE_M, cycles_lights
from factory.coordinator.claims import ClaimService
from factory.coordinator.common import CoordinatorStats, Fleet, RunState, needed_backend
from factory.coordinator.status import StatusService
from factory.errors import ConfigError
from factory.geometry.sampling import DEFAULT_LIGHT
from factory.pipelines.generate import make_pipeline
from factory.queue import keys
from factory.queue.blobs import AssetService
from factory.queue.jobs import JobTable, NewJob
from factory.scene.load import parse_config
from factory.scene.spec import SceneConfig
from schemas import physim_pb2 as pbm


def test_cycles_settings_parse_and_round_trip() -> None:
    cfg = parse_config(table_config(render={"backend": "cycles", "cycles_samples": 8, "cycles_denoise": False,
                                            "cycles_roughness": [0.2, 0.4], "cycles_threads": 2}))
    r = cfg.render
    assert (r.backend, r.cycles_samples, r.cycles_denoise, r.cycles_roughness, r.cycles_threads) == ("cycles", 8, False, (0.2, 0.4), 2)
    assert SceneConfig.from_json(cfg.to_json()) == cfg  # ranges come back as tuples


@pytest.mark.parametrize(("field", "value", "says"), [
    ("cycles_samples", 0, "render.cycles_samples: must be an integer >= 1, got 0"),
    ("cycles_roughness", [0.5, 1.5], "render.cycles_roughness: must be [min, max] with 0 <= min <= max <= 1, got [0.5, 1.5]"),
    ("cycles_specular", [0.6, 0.2], "render.cycles_specular: must be [min, max] with min <= max"),
    ("cycles_denoise", "yes", "render.cycles_denoise: must be true or false"),
    ("backend", "blender", "render.backend"),
    ("cycles_seed", 3, "cycles_seed"),
])
def test_bad_cycles_settings_are_refused_by_name(field: str, value: Any, says: str) -> None:
    with pytest.raises(ConfigError, match=says.replace("[", r"\[").replace("]", r"\]")):
        parse_config(table_config(render={"backend": "cycles", field: value}))


def test_generators_that_are_not_physics_scenes_refuse_cycles() -> None:
    cfg = parse_config(table_config(render={"backend": "cycles"}))
    for generator in ("uniform", "reality"):
        with pytest.raises(ConfigError, match="render.backend: cycles draws physics scenes"):
            make_pipeline(cfg, generator)
    assert make_pipeline(cfg, "physics_light")[1].cfg.render.backend == "cycles"


def test_lights_follow_the_sample() -> None:
    target = np.array([0.0, 0.0, 0.1])
    T_world_cam = np.eye(4)
    T_world_cam[:3, 3] = [0.5, 0.0, 0.6]
    lights = cycles_lights(DEFAULT_LIGHT, target, T_world_cam)
    d = np.asarray(DEFAULT_LIGHT.direction) / np.linalg.norm(DEFAULT_LIGHT.direction)
    np.testing.assert_allclose(lights["key"]["position"], target + KEY_DISTANCE_M * d)
    np.testing.assert_allclose(lights["fill"]["position"][:2], [0.5, 0.0])  # above the camera
    assert lights["fill"]["position"][2] > 0.6
    assert lights["key"]["power_w"] > 0 and lights["fill"]["power_w"] > 0 and min(lights["world"]) > 0
    brighter = cycles_lights(replace(DEFAULT_LIGHT, intensity=1.3), target, T_world_cam)
    assert brighter["key"]["power_w"] > lights["key"]["power_w"] and brighter["world"][0] > lights["world"][0]


def test_a_missing_blender_python_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    missing = tmp_path / "no-blender" / "python"
    monkeypatch.setenv(ENV, str(missing))
    why = cycles_unavailable()
    assert why is not None and f"{ENV}={missing} is not an executable Python" in why and "make setup" in why
    with BlenderProcess() as blender, pytest.raises(BlenderUnavailable, match=f"needs Blender's Python: {ENV}={missing}"):
        blender.request({"op": "render"})
    no_bpy = tmp_path / "python"  # an interpreter without bpy
    no_bpy.symlink_to(Path(sys.executable))
    monkeypatch.setenv(ENV, str(no_bpy))
    assert "has no bpy" in (cycles_unavailable() or "")


@dataclass
class _Query:
    key_expr: str
    payload: Any

    def reply(self, key: str, data: bytes) -> None:
        raise AssertionError("claim() returns its reply")


def _claim(service: ClaimService, worker: str, backends: list[str]) -> pbm.ClaimReply:
    req = pbm.ClaimRequest(worker_id=worker, kind="render", claimant=(worker.encode() * 32)[:32], render_backends=backends)
    return service.claim(_Query(keys.claim("r", "render"), zenoh.ZBytes(req.SerializeToString())))  # type: ignore[arg-type]


def test_a_cycles_run_hands_render_jobs_only_to_workers_that_render_with_cycles(tmp_path: Path) -> None:
    cfg, pipe = make_pipeline(parse_config(table_config(render={"backend": "cycles"})), "physics")
    assert needed_backend(pipe, "render") == "cycles" and needed_backend(pipe, "simulate") is None
    table = JobTable(tmp_path / "jobs.sqlite")
    table.add([NewJob(f"render-{i:06d}", "render", i, i, b"") for i in range(2)])
    fleet, state = Fleet(), RunState(table)
    refused: list[str] = []
    service = ClaimService(table, pipe, "r", lease_s=10.0, fleet=fleet, state=state, reject=lambda r, d: refused.append(r))
    status = StatusService("r", table, CoordinatorStats(), fleet=fleet, assets=AssetService(cfg), refusals_file=None,
                           state=state, needs_backend=needed_backend(pipe, "render"))
    for w in ("blind", "seeing"):
        fleet.up(w, "render")
    reply = _claim(service, "blind", [])
    assert not reply.has_job and reply.reason.startswith("needs-backend cycles: the render jobs of run r are drawn with cycles")
    assert status.status()["unserved_backends"] == ["cycles"] and not refused  # waiting, said by name; nothing failed
    assert table.counts()["render"].get("queued") == 2
    reply = _claim(service, "seeing", ["cycles"])
    assert reply.has_job and reply.job.kind == "render"
    assert status.status()["unserved_backends"] == []
    fleet.down("seeing", "render")  # the only worker with cycles left: waiting again
    assert status.status()["unserved_backends"] == ["cycles"]
    table.close()


def test_an_egl_run_ignores_what_workers_render_with(tmp_path: Path) -> None:
    _, pipe = make_pipeline(parse_config(table_config()), "physics")
    table = JobTable(tmp_path / "jobs.sqlite")
    table.add([NewJob("render-000000", "render", 0, 0, b"")])
    fleet = Fleet()
    fleet.up("old", "render")
    service = ClaimService(table, pipe, "r", lease_s=10.0, fleet=fleet, state=RunState(table), reject=lambda r, d: None)
    assert _claim(service, "old", []).has_job
    table.close()
