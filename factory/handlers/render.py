"""`render` worker: render every view of a settled scene, return RenderOutput; for the `reality`
generator, as captures with a domain gap (backends/render/reality.py), labelled source "reality"."""

from __future__ import annotations

from typing import Any

import numpy as np

from factory.backends.render.renderer import Renderer
from factory.errors import Fatal, Retry
from factory.queue.blobs import resolve as resolve_assets
from factory.scene.spec import SceneConfig
from factory.store.messages import objects_from_proto, view_to_proto
from schemas import physim_pb2 as pbm

CYCLES = "cycles"


def renderer_for(ctx: dict[str, Any], backend: str) -> Renderer:
    """One renderer per worker process and backend (the EGL plugin is slow to load); the
    cycles backend's labels come from the `auto` one. `egl` and `auto` share one renderer
    where EGL loaded: a second EGL renderer in the process leaves the first one's frames
    without its own bodies (a test module's renderer drew another client's scene)."""
    backend = "auto" if backend == CYCLES else backend
    if backend in ("auto", "egl"):
        for r in (ctx.get("renderer:egl"), ctx.get("renderer:auto")):
            if r is not None and r.backend == "egl":
                return r
    key = f"renderer:{backend}"
    if key not in ctx:
        ctx[key] = Renderer(backend)
    return ctx[key]


def blender_for(ctx: dict[str, Any]) -> Any:
    """One Blender process per worker process, started by the first cycles job and kept."""
    if "blender" not in ctx:
        from factory.backends.blender import BlenderProcess

        ctx["blender"] = BlenderProcess()
    return ctx["blender"]


def render_backends() -> tuple[list[str], dict[str, str]]:
    """The render backends beyond pybullet's that this host can run (a worker's claims list
    them), and why it cannot run the others."""
    from factory.backends.blender import cycles_unavailable

    why = cycles_unavailable()
    return ([CYCLES], {}) if why is None else ([], {CYCLES: why})


def warm_up(ctx: dict[str, Any]) -> None:
    """Load the EGL plugin before the first job (about a second)."""
    renderer_for(ctx, "auto")


def handle(job: pbm.Job, ctx: dict[str, Any]) -> bytes:
    req = pbm.RenderJob.FromString(job.payload)
    try:
        cfg = SceneConfig.from_json(req.config_json)
    except (KeyError, TypeError, ValueError) as exc:
        raise Fatal(f"render job {job.job_id}: bad config_json: {exc}") from exc
    cfg = resolve_assets(cfg, ctx, job.run)  # every mesh a verified copy, fetched by content
    renderer = renderer_for(ctx, cfg.render.backend)
    cycles = cfg.render.backend == CYCLES
    if cycles and (req.mode or cfg.reality.enabled):
        raise Fatal(f"render job {job.job_id}: the cycles backend draws physics scenes only, not "
                    f"{'mode ' + repr(req.mode) if req.mode else 'reality captures'}")
    if req.mode == "paste":
        from factory.backends.render.paste import render_pasted

        return render_pasted(cfg, req.scene.scene_index, renderer).SerializeToString()
    if req.mode:
        raise Fatal(f"render job {job.job_id}: unknown mode {req.mode!r}")
    cams = np.asarray(req.scene.T_world_cams, float)
    if cams.size % 16:
        raise Fatal(f"render job {job.job_id}: T_world_cams has {cams.size} numbers, not a multiple of 16")
    poses = list(cams.reshape(-1, 4, 4)) if cams.size else None
    objects = objects_from_proto(req.scene)
    source = "synthetic"
    if cfg.reality.enabled:
        from factory.backends.render.reality import render_reality

        other = cfg.reality.rgb_renderer == "tiny" and renderer.backend != "tiny"
        views = render_reality(cfg, req.scene.scene_index, objects, renderer, renderer_for(ctx, "tiny") if other else None,
                               camera_poses=poses)
        source = "reality"
    elif cycles:
        from factory.backends.blender import BlenderUnavailable
        from factory.backends.render.cycles import render_cycles

        try:
            views = render_cycles(cfg, req.scene.scene_index, objects, renderer, blender_for(ctx), camera_poses=poses)
        except BlenderUnavailable as exc:  # this host's fault, not the job's: another worker may have Blender
            raise Retry(str(exc), delay_s=5.0) from exc
    else:
        views = renderer.render_scene(cfg, req.scene.scene_index, objects, camera_poses=poses)
    out = pbm.RenderOutput(scene_index=req.scene.scene_index)
    out.views.extend(view_to_proto(v, scene_index=req.scene.scene_index, K=cfg.intrinsics.K, source=source) for v in views)
    return out.SerializeToString()
