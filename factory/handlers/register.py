"""`register` worker: label one capture by pose estimation. Stateless: the capture and the
detector are read through the coordinator's store API; models are prepared once per process."""

from __future__ import annotations

import hashlib
from typing import Any

from factory.errors import Fatal
from factory.geometry.registration import RegisterParams, params_from_json
from factory.handlers.capture import Models, detector_boxes, gt_boxes, label_views, load_background, to_view
from factory.scene.spec import SceneConfig
from schemas import physim_pb2 as pbm


def _params(text: str) -> RegisterParams:
    try:
        return params_from_json(text)
    except (TypeError, ValueError) as exc:
        raise Fatal(f"register params_json: {exc}") from exc


def _cached(ctx: dict[str, Any], key: str, make: Any) -> Any:
    if key not in ctx:
        ctx[key] = make()
    return ctx[key]


def _detector(ctx: dict[str, Any], source: Any) -> tuple[Any, list[str]]:
    """The detector of `source`'s newest checkpoint, prepared once per process: its digest is
    read first, and the checkpoint itself streamed only when no model of that sha256 is held."""
    from factory.backends.detector.checkpoint import load_checkpoint_bytes, model_from_checkpoint

    key = "detector:" + str(source.checkpoint_digest()["sha256"])
    if key in ctx:
        return ctx[key]
    data = source.checkpoint()
    # keyed by what came: a newer checkpoint may have landed between the digest and the stream
    key = "detector:" + hashlib.sha256(data).hexdigest()
    return _cached(ctx, key, lambda: model_from_checkpoint(load_checkpoint_bytes(data, f"{source.name}/checkpoint")))


def _background(ctx: dict[str, Any], params: RegisterParams, run: str) -> Any:
    """The job's background scan in the capture's world frame (None without one), once per
    process: named by its sha256, fetched from the run's coordinator as an asset through the
    worker's session (verified and kept in the asset cache, never read from the path, which is
    the coordinator's); only without a session the path itself, checked against the sha256. A
    job that names the path alone (an older coordinator's) reads the path."""
    from factory.queue.blobs import resolve_file

    def load() -> Any:
        path = params.background_cloud
        if params.background_sha256:
            path = str(resolve_file(params.background_sha256, path, ctx.get("session"), run))
        return load_background(path, params.background_T_world)

    return _cached(ctx, f"background:{params.background_sha256 or params.background_cloud}:{params.background_T_world}", load)


def label(req: pbm.RegisterJob, ctx: dict[str, Any], capture: Any, model_source: Any = None, run: str = "") -> pbm.RegisterOutput:
    """The register job on views read from `capture` (and a detector from `model_source`)."""
    from factory.queue.blobs import resolve

    cfg = resolve(SceneConfig.from_json(req.config_json), ctx, run)  # the models fetched by content
    params = _params(req.params_json)
    digest = hashlib.sha256(req.config_json.encode()).hexdigest()
    models = _cached(ctx, f"models:{digest}:{params.voxel_m}:{params.seed}", lambda: Models(cfg, params.voxel_m, params.seed))
    background = _background(ctx, params, run)
    got = capture.scene_views(req.scene_index)  # the whole scene in one store read
    missing = [v for v in req.view_indices if v not in got]
    if missing:
        raise Fatal(f"capture {capture.name} has no views {missing} of scene {req.scene_index}")
    images = [got[v] for v in req.view_indices]
    classes = list(models.models)
    detections, views = None, None
    if req.boxes == "gt":
        boxes = gt_boxes(images, classes)
    elif req.boxes == "model":
        if model_source is None:
            raise Fatal("register job with boxes = model names no model_run")
        detector, det_classes = _detector(ctx, model_source)
        views = {v.view_index: to_view(v) for v in images} if params.consensus else None
        diameters = {c: models.reg[c].model.diameter_m for c in classes}
        boxes, detections = detector_boxes(detector, det_classes, images, classes, params.score_threshold, views, diameters,
                                            models.caps)
    else:
        raise Fatal(f"register job boxes {req.boxes!r}: expected gt or model")
    _, out = label_views(cfg, models, req.scene_index, images, boxes, params, background, detections, views, int(ctx.get("threads", 1)))
    return out


def handle(job: pbm.Job, ctx: dict[str, Any]) -> bytes:
    from factory.backends.detector.data import RemoteRun

    req = pbm.RegisterJob.FromString(job.payload)
    session = ctx.get("session")
    if session is None:
        raise Fatal("the register handler needs the worker's zenoh session (ctx['session'])")
    model_source = RemoteRun(session, req.model_run) if req.model_run else None
    return label(req, ctx, RemoteRun(session, req.capture_run), model_source, run=job.run).SerializeToString()
