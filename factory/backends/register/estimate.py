"""One capture (a multi-view RGB-D scene) labelled by pose estimation: per object, fuse its
boxes' depth into a cloud, register its model, score the pose, and project accepted poses into
every view. A registration that fails its thresholds yields no label, never a default pose."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from factory.backends.register.cloud import CloudStats, Environment, exclusive, finish, fuse
from factory.backends.register.methods import Registration
from factory.backends.register.projection import Caster, Projection, project
from factory.geometry.labels import box_iou
from factory.geometry.registration import Box, RegisterParams, ViewGeometry, depth_violation, free_space_violation
from factory.geometry.transforms import invert
from schemas import physim_pb2 as pbm


@dataclass(frozen=True)
class View:
    index: int
    K: np.ndarray
    T_world_cam: np.ndarray
    depth_m: np.ndarray
    width: int
    height: int


@dataclass
class ObjectResult:
    class_name: str
    class_id: int
    accepted: bool
    reason: str
    T_world_obj: np.ndarray | None = None
    lcp: float = 0.0
    rmse_m: float = float("inf")
    box_agreement: float = 0.0
    depth_violation: float = 1.0
    views_with_box: int = 0
    cloud: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    stats: CloudStats | None = None
    seconds: float = 0.0
    projections: dict[int, Projection] = field(default_factory=dict)


def _score(res: ObjectResult, projections: dict[int, Projection], views: dict[int, View],
           boxes: dict[int, list[Box]], params: RegisterParams) -> None:
    ious, viol_px, both_px = [], 0.0, 0
    for vi, pr in projections.items():
        d = views[vi].depth_m
        both = int(((pr.depth_m > 0) & (d > 0)).sum())
        viol_px += depth_violation(pr.depth_m, d, params.visible_tol_m) * both
        both_px += both
        for b in boxes.get(vi, [])[:1]:
            ious.append(box_iou(pr.visible_box, b) if pr.visible_box and pr.px_visible >= params.min_visible_px else 0.0)
    res.box_agreement = float(np.mean(ious)) if ious else 0.0
    res.depth_violation = viol_px / both_px if both_px else 1.0


def _verdict(res: ObjectResult, params: RegisterParams) -> str:
    if res.lcp < params.min_lcp:
        return f"lcp {res.lcp:.2f} < {params.min_lcp}"
    if res.rmse_m > params.max_rmse_m:
        return f"inlier rmse {res.rmse_m * 1000:.1f} mm > {params.max_rmse_m * 1000:.1f} mm"
    if res.depth_violation > params.max_depth_violation:
        return f"depth violation {res.depth_violation:.2f} > {params.max_depth_violation}"
    if res.box_agreement < params.min_box_agreement:
        return f"box agreement {res.box_agreement:.2f} < {params.min_box_agreement}"
    return "accepted"


def geometry(views: dict[int, View], boxes: dict[int, list[Box]]) -> list[ViewGeometry]:
    return [ViewGeometry(v.K, v.T_world_cam, v.depth_m, tuple(boxes.get(i, []))) for i, v in sorted(views.items())]


def object_clouds(regs: dict[str, Registration], views: dict[int, View], boxes: dict[str, dict[int, list[Box]]],
                  env: Environment, params: RegisterParams) -> dict[str, tuple[np.ndarray, CloudStats | None]]:
    """Every class's cleaned cloud: fused box segments, each point to the class whose boxes
    explain it best, then the environment's cleaning."""
    geo = {c: geometry(views, boxes.get(c, {})) for c in regs}
    fused = {c: fuse(g, min(regs[c].model.diameter_m, 0.5)) for c, g in geo.items() if any(x.boxes for x in g)}
    kept = exclusive(fused, {c: geo[c] for c in fused})
    out: dict[str, tuple[np.ndarray, CloudStats | None]] = {c: (np.zeros((0, 3)), None) for c in regs}
    for c, pts in kept.items():
        out[c] = finish(pts, env, voxel_m=params.voxel_m, raw=len(fused[c][0]))
    return out


def register_object(class_name: str, class_id: int, reg: Registration, caster: Caster, views: dict[int, View],
                    boxes: dict[int, list[Box]], cloud: np.ndarray, stats: CloudStats | None, params: RegisterParams) -> ObjectResult:
    """Register, score one object's cloud; projections only when the pose is accepted."""
    t0 = time.perf_counter()
    res = ObjectResult(class_name, class_id, False, "", views_with_box=sum(1 for i in views if boxes.get(i)), cloud=cloud, stats=stats)
    if not res.views_with_box:
        res.reason = "no box in any view"
        return res
    if len(res.cloud) < params.min_points:
        res.reason = f"cloud of {len(res.cloud)} points < {params.min_points}"
        res.seconds = time.perf_counter() - t0
        return res
    geo = geometry(views, {})
    fit = reg.run(res.cloud, params.method, params.seed, lambda pts: free_space_violation(pts, geo, params.visible_tol_m))
    res.T_world_obj, res.lcp, res.rmse_m = fit.T_world_obj, fit.lcp, fit.rmse_m
    projections = {i: project(caster, v.K, v.T_world_cam, fit.T_world_obj, v.depth_m, params.visible_tol_m) for i, v in views.items()}
    _score(res, projections, views, boxes, params)
    res.reason = _verdict(res, params)
    res.accepted = res.reason == "accepted"
    if res.accepted:
        res.projections = projections
    res.seconds = time.perf_counter() - t0
    return res


def view_labels(scene_index: int, view: View, results: list[ObjectResult], params: RegisterParams) -> tuple[pbm.ViewLabels, np.ndarray]:
    """Auto labels and an instance mask of one view from the accepted poses (nearest surface wins)."""
    lab = pbm.ViewLabels(scene_index=scene_index, view_index=view.index, width=view.width, height=view.height,
                         K=view.K.reshape(-1).tolist(), T_world_cam=view.T_world_cam.reshape(-1).tolist(), source="auto")
    mask = np.zeros((view.height, view.width), np.uint16)
    zbuf = np.full((view.height, view.width), np.inf)
    accepted = [r for r in results if r.accepted]
    for k, r in enumerate(accepted):
        pr = r.projections[view.index]
        near = pr.visible & (pr.depth_m < zbuf)
        mask[near] = k + 1
        zbuf[near] = pr.depth_m[near]
    for k, r in enumerate(accepted):
        pr = r.projections[view.index]
        assert r.T_world_obj is not None
        T_cam_obj = invert(view.T_world_cam) @ r.T_world_obj
        own = mask == k + 1
        n_vis = int(own.sum())
        o = lab.objects.add(instance_id=k + 1, class_name=r.class_name, class_id=r.class_id, visib_fract=n_vis / pr.px_all if pr.px_all else 0.0,
                            px_count_all=pr.px_all, R_cam_obj=T_cam_obj[:3, :3].reshape(-1).tolist(),
                            t_cam_obj_mm=(T_cam_obj[:3, 3] * 1000.0).tolist(), in_view=pr.amodal_box is not None)
        if pr.amodal_box is not None:
            o.amodal_box.x1, o.amodal_box.y1, o.amodal_box.x2, o.amodal_box.y2 = pr.amodal_box
        ys, xs = np.nonzero(own)
        if n_vis >= params.min_visible_px:
            o.px_count_visib = n_vis
            o.visible_box.x1, o.visible_box.y1 = float(xs.min()), float(ys.min())
            o.visible_box.x2, o.visible_box.y2 = float(xs.max() + 1), float(ys.max() + 1)
        o.low_visibility = n_vis < params.min_visible_px
    return lab, mask
