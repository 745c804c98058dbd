"""A capture's views, boxes (ground truth or detector), models and environment, turned into a
RegisterOutput: the poses with their scores, the fused clouds and the auto labels."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from factory.backends.register.cloud import Environment, occluding_depth, scan_spacing
from factory.backends.register.estimate import ObjectResult, RegisterParams, View, object_clouds, register_object, view_labels
from factory.backends.register.methods import SHARED_DRAWS, Model, Registration, model_from_mesh
from factory.backends.register.projection import Caster
from factory.backends.register.threads import each_object
from factory.geometry.camera import backproject
from factory.geometry.registration import Box, Boxes
from factory.geometry.surface import inner_height
from factory.scene.spec import SceneConfig
from schemas import physim_pb2 as pbm


def to_view(v: pbm.ViewImages) -> View:
    lab = v.labels
    depth = np.frombuffer(v.depth_mm, "<u2").reshape(lab.height, lab.width).astype(np.float32) / 1000.0
    return View(v.view_index, np.asarray(lab.K, float).reshape(3, 3), np.asarray(lab.T_world_cam, float).reshape(4, 4),
                depth, lab.width, lab.height)


def gt_boxes(views: list[pbm.ViewImages], classes: list[str], min_px: int = 1) -> Boxes:
    """The ground-truth visible boxes of the modelled classes."""
    out: Boxes = {}
    for v in views:
        for o in v.labels.objects:
            if o.class_name in classes and o.px_count_visib >= min_px:
                b = o.visible_box
                out.setdefault(o.class_name, {}).setdefault(v.view_index, []).append((b.x1, b.y1, b.x2, b.y2))
    return out


def environment(cfg: SceneConfig, views: list[View], params: RegisterParams, background: np.ndarray | None) -> Environment:
    """The surface's bounds when the capture's world frame is the configuration's (cameras posed),
    otherwise the dominant plane is the surface."""
    crop = params.crop
    if crop == "auto":
        crop = "plane" if all(np.allclose(v.T_world_cam, np.eye(4)) for v in views) else "surface"
    if crop == "plane":  # the supporting plane, fitted once on every view's depth: objects lie above it
        return Environment(T_world_region=support_plane(views, params), region_height_m=0.5, background_world=background,
                           floor_clearance_m=2.4 * params.voxel_m)  # the plane fit's 2-voxel band, and a margin
    if crop == "surface":
        s = cfg.surface
        height = inner_height(s)
        return Environment(T_world_region=s.T, region_half_xy=(s.size[0] / 2, s.size[1] / 2),
                           region_height_m=height - 0.005 if np.isfinite(height) else 0.5, background_world=background,
                           wall_inset_m=0.005 if s.kind != "table" else 0.0, open_front_m=0.03 if s.kind == "shelf_bin" else 0.0,
                           walls=s.kind != "table")
    return Environment(background_world=background)


def support_plane(views: list[View], params: RegisterParams, stride: int = 4) -> np.ndarray:
    """T_world_plane of the dominant plane of all views' depth, z towards the cameras."""
    from factory.geometry.registration import fit_plane, plane_frame
    from factory.geometry.transforms import transform_points

    pts = []
    for v in views:
        d = v.depth_m[::stride, ::stride]
        r, c = np.nonzero(d > 0)
        z = d[r, c]
        pts.append(transform_points(v.T_world_cam, backproject(v.K, c * stride, r * stride, z)))
    normal, offset, _ = fit_plane(np.concatenate(pts), 2 * params.voxel_m, np.random.default_rng(params.seed))
    return plane_frame(normal, offset, np.mean([v.T_world_cam[:3, 3] for v in views], axis=0))


class Models:
    """Registration models per class of a configuration, prepared once per worker process."""

    def __init__(self, cfg: SceneConfig, voxel_m: float, seed: int = 0) -> None:
        from factory.backends.register.consensus import instance_caps
        from factory.scene.meshes import load_mesh

        self.models: dict[str, Model] = {}
        for o in cfg.objects:
            if o.class_name not in self.models:
                self.models[o.class_name] = model_from_mesh(load_mesh(o), o.class_name, seed=seed)
        self.caps = instance_caps(cfg)  # the instances of a class one capture may show
        self.reg = {c: Registration(m, voxel_m) for c, m in self.models.items()}
        self.casters = {c: Caster(m) for c, m in self.models.items()}


def load_background(path: str, T_world_cloud: tuple[float, ...] = ()) -> np.ndarray | None:
    """The empty-surface scan in the capture's world frame."""
    if not path:
        return None
    import open3d as o3d

    from factory.errors import ConfigError

    if not Path(path).is_file():
        raise ConfigError(path, "background_cloud", "missing")
    pts = np.asarray(o3d.io.read_point_cloud(path).points)
    if not len(pts):
        raise ConfigError(path, "background_cloud", "holds no points")
    if T_world_cloud:
        from factory.geometry.transforms import transform_points

        pts = transform_points(np.asarray(T_world_cloud, float).reshape(4, 4), pts)
    return pts


def instance_boxes(boxes: Boxes, views: dict[int, View], models: Models) -> Boxes:
    """The boxes keyed by instance: each class the configuration holds more than once split into
    instances across the views (consensus.consistent_boxes, every box scored 1: ground truth has
    no scores); boxes already keyed by instance, and every other class, as they are."""
    from factory.backends.register.consensus import INSTANCE_SEP, consistent_boxes

    out: Boxes = {}
    for k, per_view in boxes.items():
        if INSTANCE_SEP in k or models.caps.get(k, 1) <= 1 or k not in models.reg:
            out[k] = per_view
            continue
        out.update(consistent_boxes({k: {i: [(1.0, b) for b in bs] for i, bs in per_view.items()}}, views,
                                    {k: models.reg[k].model.diameter_m}, models.caps))
    return out


def label_views(cfg: SceneConfig, models: Models, scene_index: int, images: list[pbm.ViewImages], boxes: Boxes,
                params: RegisterParams, background: np.ndarray | None = None,
                detections: list[tuple[int, str, Box, float]] | None = None,
                views: dict[int, View] | None = None, threads: int = 1) -> tuple[list[ObjectResult], pbm.RegisterOutput]:
    """Register every modelled class of one capture; `detections` (all of them, with scores) are
    recorded instead of `boxes` when the boxes came from a detector; `views`: `images` already
    decoded (to_view), when the caller has them; `threads`: this many objects searched at a time,
    each on this many threads (the same labels on any number)."""
    from factory.backends.register.consensus import class_of, instance_of

    views = views or {v.view_index: to_view(v) for v in images}
    if detections is None:  # a detector's boxes went through the consensus already (detector_boxes), split by instance there
        boxes = instance_boxes(boxes, views, models)
    env = environment(cfg, list(views.values()), params, background)
    if env.background_world is not None and len(env.background_world):  # the known surface hides what the sensor missed
        spacing = scan_spacing(env.background_world)
        views = {i: replace(v, occlusion_m=occluding_depth(v.depth_m, v.K, v.T_world_cam, env.background_world, spacing))
                 for i, v in views.items()}
    t0 = time.perf_counter()
    keys = [k for c in models.models for k in [c, *sorted((k for k in boxes if k != c and class_of(k) == c), key=instance_of)]]
    clouds = object_clouds({k: models.reg[class_of(k)] for k in keys}, views, boxes, env, params, threads)
    fuse_s = time.perf_counter() - t0

    def registered(k: str) -> ObjectResult:
        c = class_of(k)
        r = register_object(c, cfg.class_id(c), models.reg[c], models.casters[c], views, boxes.get(k, {}), *clouds[k], params, env, threads)
        r.instance = instance_of(k)
        return r

    t0 = time.perf_counter()
    # side by side, but where the method draws from open3d's one process-wide generator (in order, on one thread)
    results = each_object(registered, keys, 1 if params.method in SHARED_DRAWS else threads)
    wall, own = time.perf_counter() - t0, sum(r.seconds for r in results)
    for r in results:  # the capture's registration time (fusion included) shared in proportion to the objects' own searches, which overlap
        r.seconds = fuse_s / len(results) + (wall * r.seconds / own if own > 0 else wall / len(results))
    out = pbm.RegisterOutput(scene_index=scene_index, method=params.method)
    for r in results:
        o = out.objects.add(class_name=r.class_name, class_id=r.class_id, instance=r.instance, accepted=r.accepted, reason=r.reason,
                            lcp=r.lcp, rmse_m=r.rmse_m if np.isfinite(r.rmse_m) else -1.0, box_agreement=r.box_agreement,
                            depth_violation=r.depth_violation, surface_agreement=r.surface_agreement,
                            segment_points=r.segment_points, box_inside=r.box_inside, views_with_box=r.views_with_box, cloud_points=len(r.cloud),
                            segment_inside=r.segment_inside, segment_inside_carved=r.segment_inside_carved, wall_share=r.wall_share,
                            seconds=r.seconds, cloud_xyz=np.asarray(r.cloud, "<f4").tobytes())
        if r.T_world_obj is not None:
            o.T_world_obj.extend(r.T_world_obj.reshape(-1).tolist())
    for v in sorted(views.values(), key=lambda v: v.index):
        lab, mask = view_labels(scene_index, v, results, params)
        out.views.add(view_index=v.index, mask=mask.astype("<u2").tobytes(), labels=lab)
    if detections is None:
        detections = [(vi, class_of(k), b, 1.0) for k, per_view in sorted(boxes.items()) for vi, bs in sorted(per_view.items()) for b in bs]
    for vi, c, b, sc in detections:
        out.boxes.add(view_index=vi, class_name=c, box=pbm.Box2D(x1=b[0], y1=b[1], x2=b[2], y2=b[3]), score=sc)
    return results, out


def detector_boxes(detector: Any, classes: list[str], images: list[pbm.ViewImages], wanted: list[str],
                   score_threshold: float, views: dict[int, View] | None = None,
                   diameters: dict[str, float] | None = None,
                   caps: dict[str, int] | None = None) -> tuple[Boxes, list[tuple[int, str, Box, float]]]:
    """Per class (with `views`: per instance, up to `caps` of a class) and view, the detection at
    or above the threshold that is kept (with `views`: the one that agrees with the other views,
    factory.backends.register.consensus; without: the best score), and all detections."""
    from factory.backends.detector.engine import predict
    from factory.backends.register.consensus import consistent_boxes
    from factory.store.messages import decode_rgb

    preds = predict(detector, [decode_rgb(v.rgb_png) for v in images])
    cands: dict[str, dict[int, list[tuple[float, Box]]]] = {}
    every = []
    for v, p in zip(images, preds):
        for b, lab, sc in zip(p["boxes"], p["labels"], p["scores"]):
            name = classes[int(lab) - 1]
            box = tuple(float(x) for x in b)
            every.append((v.view_index, name, box, float(sc)))
            if name in wanted and sc >= score_threshold:
                cands.setdefault(name, {}).setdefault(v.view_index, []).append((float(sc), box))  # type: ignore[arg-type]
    for per_view in cands.values():
        for bs in per_view.values():
            bs.sort(key=lambda sb: -sb[0])
    if views is not None:
        return consistent_boxes(cands, views, diameters or {}, caps), every
    return {c: {i: [bs[0][1]] for i, bs in per_view.items()} for c, per_view in cands.items()}, every
