"""`simulate` worker: settle one scene, return its SceneState."""

from __future__ import annotations

from typing import Any

import numpy as np

from factory.backends.physics.settle import settle
from factory.errors import Fatal
from factory.geometry.reference import SolvedRig, solve_rig
from factory.geometry.sampling import STAGE_REFERENCE_CAMERAS, rng_for
from factory.queue.blobs import resolve as resolve_assets
from factory.scene.cameras import scene_camera_poses
from factory.scene.spec import SceneConfig
from factory.scene.state import SettledScene
from factory.store.messages import scene_to_proto
from schemas import physim_pb2 as pbm


def handle(job: pbm.Job, ctx: dict[str, Any]) -> bytes:
    req = pbm.SimulateJob.FromString(job.payload)
    try:
        cfg = SceneConfig.from_json(req.config_json)
    except (KeyError, TypeError, ValueError) as exc:
        raise Fatal(f"simulate job {job.job_id}: bad config_json: {exc}") from exc
    cfg = resolve_assets(cfg, ctx, job.run)  # every mesh a verified copy, fetched by content
    if req.HasField("previous"):
        return rearranged(cfg, req).SerializeToString()
    scene = settle(cfg, req.scene_index)
    msg = scene_to_proto(scene, seed=cfg.seed)
    if req.references:
        rig = solve_cameras(cfg, scene, req.references)
        msg.T_world_cams.extend(np.concatenate([T.reshape(-1) for T in rig.T_world_cams]).tolist())
        msg.reference_matches, msg.solved_cameras = rig.matches, rig.solved
    return msg.SerializeToString()




def rearranged(cfg: SceneConfig, req: pbm.SimulateJob) -> pbm.SceneState:
    """The next capture of a reconfigured scene: the arm moves one object of the previous one,
    the scene settles, and the cameras come from the arm's forward kinematics."""
    from factory.backends.physics.arm.reconfigure import ReconfigureError, reconfigure

    try:
        r = reconfigure(cfg, req.previous, req.scene_index, cfg.seed, n_views=len(cfg.cameras))
    except (ReconfigureError, ValueError) as exc:
        raise Fatal(f"reconfigure scene {req.scene_index}: {exc}") from exc
    msg = pbm.SceneState()
    msg.CopyFrom(r.scene)
    msg.scene_index = req.scene_index
    msg.moved_instance_id = r.moved_instance_id
    del msg.T_world_cams[:]
    msg.T_world_cams.extend(np.concatenate([T.reshape(-1) for T in r.T_world_cams]).tolist())
    return msg


def solve_cameras(cfg: SceneConfig, scene: SettledScene, references: Any) -> SolvedRig:
    """Cameras for the test-distribution generator: each one sees a settled object at a real
    frame's object-in-camera pose; the rest of the scene must be in front of it."""
    refs: dict[str, list[np.ndarray]] = {}
    for r in references:
        if len(r.T_cam_obj) != 16:
            raise Fatal(f"reference pose of {r.class_name!r} has {len(r.T_cam_obj)} numbers, expected 16")
        refs.setdefault(r.class_name, []).append(np.asarray(r.T_cam_obj, float).reshape(4, 4))
    rng = rng_for(cfg.seed, STAGE_REFERENCE_CAMERAS, scene.scene_index)
    objects = [(o.class_name, o.T_world_obj) for o in scene.objects]
    return solve_rig(objects, refs, len(cfg.cameras), scene_camera_poses(cfg, scene.scene_index), scene.T_world_surface, rng)
