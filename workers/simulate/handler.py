"""`simulate` worker: settle one scene, return its SceneState."""

from __future__ import annotations

from typing import Any

from factory.config import SceneConfig
from factory.errors import Fatal
from schemas import physim_pb2 as pbm
from workers.scene.messages import scene_to_proto
from workers.simulate.physics import settle


def handle(job: pbm.Job, ctx: dict[str, Any]) -> bytes:
    req = pbm.SimulateJob.FromString(job.payload)
    try:
        cfg = SceneConfig.from_json(req.config_json)
    except (KeyError, TypeError, ValueError) as exc:
        raise Fatal(f"simulate job {job.job_id}: bad config_json: {exc}") from exc
    scene = settle(cfg, req.scene_index)
    return scene_to_proto(scene, seed=cfg.seed).SerializeToString()
