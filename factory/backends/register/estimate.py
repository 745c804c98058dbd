"""One capture (a multi-view RGB-D scene) labelled by pose estimation: per object, fuse its
boxes' depth into a cloud, register its model, score the pose, and project accepted poses into
every view. A registration that fails its thresholds yields no label, never a default pose."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from factory.backends.register.cloud import CloudStats, Environment, beyond_walls, exclusive, finish, fuse, wall_limits
from factory.backends.register.methods import POLISH_POINTS, Registration
from factory.backends.register.projection import Caster, Projection, project
from factory.backends.register.threads import pmap as _map
from factory.backends.register.threads import started
from factory.geometry.labels import box_iou
from factory.geometry.registration import Box, RegisterParams, ViewGeometry, extent_share, free_space_violation, seen_through
from factory.geometry.transforms import invert, transform_points
from schemas import physim_pb2 as pbm


@dataclass(frozen=True)
class View:
    index: int
    K: np.ndarray
    T_world_cam: np.ndarray
    depth_m: np.ndarray
    width: int
    height: int
    # what hides a posed model in this view: the sensor's depth, and where it has none the known
    # empty surface's (its scan drawn into the view, cloud.occluding_depth); None: the sensor's alone
    occlusion_m: np.ndarray | None = None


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
    surface_agreement: float = 0.0
    box_inside: float = 0.0
    segment_inside: float = 0.0  # share of the cloud inside the posed model's extent (refined only)
    segment_inside_carved: float = 0.0  # the same share of the points the views do not carve away
    wall_share: float = 0.0  # share of the posed model beyond the bin's walls (cloud.beyond_walls)
    refined: bool = False
    segment_points: int = 0
    views_with_box: int = 0
    cloud: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    stats: CloudStats | None = None
    seconds: float = 0.0
    projections: dict[int, Projection] = field(default_factory=dict)
    boxes: dict[int, list[Box]] = field(default_factory=dict)  # the boxes used, per view
    instance: int = 1  # 1, 2, ... among the capture's objects of its class


def _score(res: ObjectResult, projections: dict[int, Projection], views: dict[int, View],
           boxes: dict[int, list[Box]], params: RegisterParams) -> None:
    """The pose against what the views saw: the share of the model's pixels that the sensor saw
    through (depth violation), the share of its visible pixels where the observed surface is the
    model's (surface agreement), the projected visible boxes' IoU with the boxes used (box
    agreement) and how much of each lies inside the box used there (box inside: a detector's box
    may be loose, but holds its object)."""
    ious, inside, viol_px, both_px, agree_px, vis_px = [], [], 0, 0, 0, 0
    for vi, pr in projections.items():
        win = pr.slices()  # the pixels that hold the model's hits
        d, z = views[vi].depth_m[win], pr.depth_m[win]
        both = (z > 0) & (d > 0)
        viol_px += int(((d[both] - z[both]) > params.visible_tol_m).sum())
        both_px += int(both.sum())
        seen = pr.visible[win] & (d > 0)
        agree_px += int((np.abs(d[seen] - z[seen]) < params.surface_tol_m).sum())
        vis_px += int(seen.sum())
        for b in boxes.get(vi, [])[:1]:
            vb = pr.visible_box if pr.px_visible >= params.min_visible_px else None
            inside.append(_share_inside(vb, b) if vb else 0.0)
            ious.append(box_iou(vb, b) if vb else 0.0)
    res.box_agreement = float(np.mean(ious)) if ious else 0.0
    res.box_inside = float(np.mean(inside)) if inside else 0.0
    res.depth_violation = viol_px / both_px if both_px else 1.0
    res.surface_agreement = agree_px / vis_px if vis_px else 0.0


def _share_inside(a: Box, b: Box) -> float:
    """The share of box `a`'s area inside box `b`."""
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    area = (a[2] - a[0]) * (a[3] - a[1])
    return w * h / area if area > 0 else 0.0


def _verdict(res: ObjectResult, params: RegisterParams) -> str:
    if res.wall_share > params.max_wall_share:
        return f"beyond the bin's walls {res.wall_share:.2f} > {params.max_wall_share}"
    min_lcp = params.min_lcp_refined if res.refined else params.min_lcp
    if res.lcp < min_lcp:
        return f"lcp {res.lcp:.2f} < {min_lcp}"
    if not res.refined and res.rmse_m > params.max_rmse_m:  # refined: the views' surface agreement judges the fit (below);
        # the cloud's inlier RMSE reads its fuzz as much as the fit there (the chenille pack's, 5.3-5.9 mm from exact boxes)
        return f"inlier rmse {res.rmse_m * 1000:.1f} mm > {params.max_rmse_m * 1000:.1f} mm"
    if res.depth_violation > params.max_depth_violation:
        return f"depth violation {res.depth_violation:.2f} > {params.max_depth_violation}"
    if res.refined and res.surface_agreement < params.min_surface_agreement:
        return f"surface agreement {res.surface_agreement:.2f} < {params.min_surface_agreement}"
    if res.refined and res.views_with_box == 1:  # one view: no other to corroborate the pose
        if res.surface_agreement < params.min_surface_agreement_one_view:
            return f"surface agreement {res.surface_agreement:.2f} < {params.min_surface_agreement_one_view} (one view)"
        if res.box_agreement < params.min_box_agreement_one_view:
            return f"box agreement {res.box_agreement:.2f} < {params.min_box_agreement_one_view} (one view)"
    if res.refined and res.box_inside < params.min_box_inside:
        return f"box inside {res.box_inside:.2f} < {params.min_box_inside}"
    if res.refined and res.segment_inside < params.min_segment_inside and res.segment_inside_carved < params.min_segment_inside_carved:
        return (f"segment inside model extent {res.segment_inside:.2f} < {params.min_segment_inside} "
                f"(carved {res.segment_inside_carved:.2f} < {params.min_segment_inside_carved})")
    if not res.refined and res.box_agreement < params.min_box_agreement:
        return f"box agreement {res.box_agreement:.2f} < {params.min_box_agreement}"
    return "accepted"


def geometry(views: dict[int, View], boxes: dict[int, list[Box]]) -> list[ViewGeometry]:
    return [ViewGeometry(v.K, v.T_world_cam, v.depth_m, tuple(boxes.get(i, []))) for i, v in sorted(views.items())]


def object_clouds(regs: dict[str, Registration], views: dict[int, View], boxes: dict[str, dict[int, list[Box]]],
                  env: Environment, params: RegisterParams, threads: int = 1) -> dict[str, tuple[list[np.ndarray], CloudStats | None]]:
    """Every class's cleaned cloud as its largest clusters (largest first, `params.clusters` of
    them): fused box segments, each point to the class whose boxes explain it best, then the
    environment's cleaning. The classes' fusions, box votes and cleaning run on `threads` threads."""
    geo = {c: geometry(views, boxes.get(c, {})) for c in regs}

    def fused_of(geo: dict[str, list[ViewGeometry]]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        cs = [c for c, g in geo.items() if any(x.boxes for x in g)]
        return dict(zip(cs, _map(lambda c: fuse(geo[c], min(regs[c].model.diameter_m, 0.5)), cs, threads)))

    fused = fused_of(geo)
    kept = exclusive(fused, {c: geo[c] for c in fused}, threads=threads)
    out: dict[str, tuple[list[np.ndarray], CloudStats | None]] = {c: ([np.zeros((0, 3))], None) for c in regs}
    keep = params.clusters if params.refine else 1
    out.update(zip(kept, _map(lambda c: finish(kept[c], env, voxel_m=params.voxel_m, raw=len(fused[c][0]), keep=keep), list(kept), threads)))
    if params.refine and params.core < 1.0:  # the boxes' central parts: less of a loose box's clutter
        cores = {c: {i: [_core(b, params.core) for b in bs] for i, bs in boxes.get(c, {}).items()} for c in fused}
        geo_core = {c: geometry(views, cores[c]) for c in fused}
        fused_core = fused_of(geo_core)
        kept_core = exclusive(fused_core, geo_core, threads=threads)
        for c, (parts, _) in zip(kept_core, _map(lambda c: finish(kept_core[c], env, voxel_m=params.voxel_m, raw=len(fused_core[c][0])),
                                                 list(kept_core), threads)):
            out[c][0].extend(parts)
    return out


def _core(b: Box, share: float) -> Box:
    cx, cy, hw, hh = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2, (b[2] - b[0]) * share / 2, (b[3] - b[1]) * share / 2
    return (cx - hw, cy - hh, cx + hw, cy + hh)


def first_per_voxel(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """The indices (ascending) of each voxel's first point: np.unique over the voxel rows,
    with the rows packed into one integer each (a row-wise unique sorts 3-column rows, many
    times slower)."""
    v = np.floor(points / voxel_m).astype(np.int64)
    v -= v.min(axis=0)
    span = v.max(axis=0) + 1
    _, first = np.unique((v[:, 0] * span[1] + v[:, 1]) * span[2] + v[:, 2], return_index=True)
    return np.sort(first)


def scene_near(views: dict[int, View], env: Environment, center: np.ndarray, radius_m: float, *, stride: int = 2,
               voxel_m: float = 0.0) -> np.ndarray:
    """Every view's depth points (world) within `radius_m` of `center`, inside the environment's
    region and off its background scan: all that the sensors saw around a posed object, whatever
    the boxes were."""
    from factory.backends.register.cloud import in_region, off_background
    from factory.geometry.camera import backproject

    parts = []
    for v in views.values():
        c = invert(v.T_world_cam)[:3, :3] @ center + invert(v.T_world_cam)[:3, 3]
        if c[2] <= radius_m * 0.5:
            continue
        r_px = max(v.K[0, 0], v.K[1, 1]) * radius_m / max(1e-3, c[2] - radius_m)
        u0 = v.K[0, 0] * c[0] / c[2] + v.K[0, 2]
        v0 = v.K[1, 1] * c[1] / c[2] + v.K[1, 2]
        x1, x2 = max(0, int(u0 - r_px)), min(v.width, int(np.ceil(u0 + r_px)))
        y1, y2 = max(0, int(v0 - r_px)), min(v.height, int(np.ceil(v0 + r_px)))
        if x2 <= x1 or y2 <= y1:
            continue
        d = v.depth_m[y1:y2:stride, x1:x2:stride]
        rr, cc = np.nonzero(d > 0)
        if not len(rr):
            continue
        pts = backproject(v.K, cc * stride + x1, rr * stride + y1, d[rr, cc])
        pts = pts @ v.T_world_cam[:3, :3].T + v.T_world_cam[:3, 3]
        parts.append(pts[np.linalg.norm(pts - center, axis=1) < radius_m])
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    pts = pts[in_region(pts, env)]
    pts = pts[off_background(pts, env)]
    if voxel_m > 0 and len(pts):  # one point a voxel: the views overlap, and ICP needs no more
        pts = pts[first_per_voxel(pts, voxel_m)]
    return pts


def segment(reg: Registration, T_world_obj: np.ndarray, scene: np.ndarray, radius_m: float) -> np.ndarray:
    """The scene points within `radius_m` of the posed model: the object's points as the pose
    sees them, whatever its boxes held."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(transform_points(T_world_obj, reg.model.points)).query(scene, distance_upper_bound=radius_m)
    return scene[np.isfinite(d)]


@njit(cache=True, nogil=True, error_model="numpy")
def _agreement(points: np.ndarray, normals: np.ndarray, T_cw: np.ndarray, K: np.ndarray, depth: np.ndarray, has_box: np.ndarray,
               boxes: np.ndarray, T_world_obj: np.ndarray, visible_tol: float, surface_tol: float,
               T_region_world: np.ndarray, walls: np.ndarray) -> tuple[float, float, float, float]:
    """ViewAgreement's four terms of one pose, sample by sample (compiled: the search judges
    thousands of poses, and numpy's whole-array passes cost fifty times this loop). `points`,
    `normals`: 3 x N (a row per coordinate, so that the first pass over a view's samples, free
    of branches, runs on vector units: half the time of one branching pass; a division by a
    z <= 0 there gives inf, not an error, and the second pass skips the sample). `walls`: (half
    width + margin, half depth + margin), or empty without walls (cloud.beyond_walls'
    arithmetic)."""
    V, H, W = depth.shape
    N = points.shape[1]
    P0, P1, P2, N0, N1, N2 = points[0], points[1], points[2], normals[0], normals[1], normals[2]
    beyond = 0
    if walls.shape[0] == 2:
        M = T_region_world @ T_world_obj
        for i in range(N):
            x = M[0, 0] * P0[i] + M[0, 1] * P1[i] + M[0, 2] * P2[i] + M[0, 3]
            y = M[1, 0] * P0[i] + M[1, 1] * P1[i] + M[1, 2] * P2[i] + M[1, 3]
            if abs(x) > walls[0] or y > walls[1]:
                beyond += 1
    both = viol = seen = agree = 0.0
    iou_sum, n_box = 0.0, 0
    zs, cs, us, vs = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    for k in range(V):
        M = T_cw[k] @ T_world_obj  # the object in camera k
        m00, m01, m02, m03, m10, m11, m12, m13 = M[0, 0], M[0, 1], M[0, 2], M[0, 3], M[1, 0], M[1, 1], M[1, 2], M[1, 3]
        m20, m21, m22, m23 = M[2, 0], M[2, 1], M[2, 2], M[2, 3]
        fx, cx, fy, cy = K[k, 0, 0], K[k, 0, 2], K[k, 1, 1], K[k, 1, 2]
        for i in range(N):  # every sample in the camera: depth, facing (cos), pixel
            a, b, c = P0[i], P1[i], P2[i]
            z = m20 * a + m21 * b + m22 * c + m23
            px = m00 * a + m01 * b + m02 * c + m03
            py = m10 * a + m11 * b + m12 * c + m13
            a, b, c = N0[i], N1[i], N2[i]
            nx, ny, nz = m00 * a + m01 * b + m02 * c, m10 * a + m11 * b + m12 * c, m20 * a + m21 * b + m22 * c
            zs[i] = z
            cs[i] = -(px * nx + py * ny + z * nz) / np.sqrt(max(1e-18, px * px + py * py + z * z))
            us[i] = fx * px / z + cx
            vs[i] = fy * py / z + cy
        x1, y1, x2, y2, shown = np.inf, np.inf, -np.inf, -np.inf, 0
        boxed = has_box[k]
        for i in range(N):
            z, cos = zs[i], cs[i]
            if not z > 1e-3:  # behind the camera
                continue
            if not cos > 0:  # facing away
                continue
            uf, vf = us[i], vs[i]
            if not (uf >= 0 and uf < W and vf >= 0 and vf < H):
                continue
            obs = depth[k, int(vf), int(uf)]  # int() floors what is not negative
            show = obs <= 0  # where the sensor has no depth, the sample counts as shown
            if obs > 0:
                wt = cos / max(1e-6, z) ** 2  # the image area a sample covers
                both += wt
                if obs - z > visible_tol:
                    viol += wt
                if z <= obs + visible_tol:
                    seen += wt
                    show = True
                    if abs(obs - z) < surface_tol:
                        agree += wt
            if show and boxed:
                x1, x2, y1, y2 = min(x1, uf), max(x2, uf), min(y1, vf), max(y2, vf)
                shown += 1
        if boxed:  # the visible samples' box against the box used (box_iou's arithmetic)
            n_box += 1
            bx1, by1, bx2, by2 = boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3]
            if shown >= 3:
                inter = max(0.0, min(x2, bx2) - max(x1, bx1)) * max(0.0, min(y2, by2) - max(y1, by1))
                union = (x2 - x1) * (y2 - y1) + (bx2 - bx1) * (by2 - by1) - inter
                if union > 0:
                    iou_sum += inter / union
    return ((agree / seen if seen else 0.0), (viol / both if both else 1.0), (iou_sum / n_box if n_box else 0.0),
            beyond / max(1, N))


def _morton_order(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """The points' order along a Z-order curve through their bounding cube: points near each
    other in space mostly near each other in the order (the compiled key then reads each view's
    depth where it just read, and its branches mostly go the way they last went: a third less
    time a pose)."""
    span = float(np.ptp(points, axis=0).max()) if len(points) else 0.0
    q = ((points - points.min(axis=0)) / (span or 1.0) * (2 ** bits - 1)).astype(np.int64) if len(points) else np.zeros((0, 3), np.int64)
    code = np.zeros(len(points), np.int64)
    for b in range(bits):
        for d in range(3):
            code |= ((q[:, d] >> b) & 1) << (3 * b + d)
    return np.argsort(code, kind="stable")


class ViewAgreement:
    """A fast judge of a posed model against every view's depth and boxes, from surface samples
    rather than ray casting: per view, the samples facing the camera are projected, each weighted
    by the image area it covers (cos / z^2), and compared with the observed depth there. Gives
    _score's surface agreement and depth violation, and the mean IoU of the visible samples' box
    with the box used: close enough to rank hundreds of poses, while the verdict on the one kept
    is _score's. With a walled environment (a bin) the key also loses the share of the samples
    beyond its walls: the walls hide such a pose's wrong part from every view, so that the views
    alone cannot tell it (on the real APC bin, from a detector's loose boxes, the search kept the
    chenille pack turned end for end with a quarter of it through the side wall: its key was just
    below the right pose's, which no candidate reached)."""

    def __init__(self, model: Any, views: dict[int, View], boxes: dict[int, list[Box]], params: RegisterParams,
                 samples: int = 1000, env: Environment | None = None) -> None:
        step = max(1, len(model.points) // samples)
        near = _morton_order(model.points[::step])  # neighbours on the surface next to each other: a view's depth read in runs
        self.points = np.ascontiguousarray(model.points[::step][near], np.float64)
        self.normals = np.ascontiguousarray(model.normals[::step][near], np.float64)
        self._points_rows, self._normals_rows = np.ascontiguousarray(self.points.T), np.ascontiguousarray(self.normals.T)  # the kernel's layout
        order = sorted(views)
        self.T_cw = np.stack([invert(views[i].T_world_cam) for i in order])  # V x 4 x 4
        self.K = np.stack([views[i].K for i in order]).astype(np.float64)
        self.depth = np.ascontiguousarray(np.stack([views[i].depth_m for i in order]), np.float32)  # V x H x W
        first = [(boxes.get(i) or [None])[0] for i in order]
        self.has_box = np.array([b is not None for b in first])
        self.boxes = np.array([b if b is not None else (0.0, 0.0, 0.0, 0.0) for b in first], float)
        self.visible_tol, self.surface_tol = params.visible_tol_m, params.surface_tol_m
        limits = wall_limits(env) if env is not None else None
        self.T_region_world = np.ascontiguousarray(limits[0] if limits else np.eye(4), np.float64)
        self.walls = limits[1] if limits else np.zeros(0)

    def kernel_args(self) -> tuple[Any, ...]:
        """What the compiled key takes but the pose: _agreement's arguments bar the pose, in _climb_kernel's order."""
        return (self._points_rows, self._normals_rows, self.T_cw, self.K, self.depth, self.has_box, self.boxes, self.visible_tol,
                self.surface_tol, self.T_region_world, self.walls)

    def __call__(self, T_world_obj: np.ndarray) -> tuple[float, float, float, float]:
        """(surface agreement, depth violation, box IoU, share beyond the walls)."""
        return _agreement(self._points_rows, self._normals_rows, self.T_cw, self.K, self.depth, self.has_box, self.boxes,
                          np.ascontiguousarray(T_world_obj, np.float64), self.visible_tol, self.surface_tol, self.T_region_world, self.walls)

    def key(self, T_world_obj: np.ndarray) -> float:
        surface, violation, iou, walled = self(T_world_obj)
        return surface - violation + iou - walled


SEGMENT_RADIUS_M = 0.01  # the object's segment: the scene points this near its posed model
SEARCH_SEEDS = 2  # global-registration draws per cloud part (seed, seed + 1, ...)
HYPOTHESES_JUDGED = 60  # lcp-hypotheses: the best by the cloud's LCP, then judged by the views
HYPOTHESES_FITTED = 3  # ... and the best of those by the views through ICP (2 gave 8 wrong labels in the robustness cases, 3 to 6 none)
SETTLE_SLACK = 0.02  # the views' key a pose may lose to sit exactly on its cloud
SEARCH_KEEP = 6  # candidate poses (all parts, draws and half-turns) that lie apart, climbed (4 missed the chenille
# pack's pose from boxes at IoU 0.9 of the truth: docs/results/labelling.md)
# an object boxed in one view only: its key is one view's, cheap, and nothing else corroborates the
# pose, so the search draws and climbs more (on the real LM-O frame from ground-truth boxes, 7 of
# 8 objects posed against 6 with the multi-view numbers; docs/results/labelling.md)
ONE_VIEW_SEEDS = 6
ONE_VIEW_KEEP = 10
SEGMENT_MARGIN_M = 0.02  # the object's cloud may lie this far outside the posed model's extent (noise, parts the mesh lacks)


def _half_turns(centre: np.ndarray, axes: np.ndarray) -> list[np.ndarray]:
    """The identity and half a turn about each of the model's principal axes, through its centre
    (a flat or boxy object's front/back and end-for-end mix-ups)."""
    out = [np.eye(4)]
    for j in range(3):
        a = axes[:, j]
        flip = np.eye(4)
        flip[:3, :3] = 2 * np.outer(a, a) - np.eye(3)
        flip[:3, 3] = centre - flip[:3, :3] @ centre
        out.append(flip)
    return out


# a cloud part of more than POLISH_POINTS points: its candidates settled on one point in each
# voxel of this size (a shelf object's part: a quarter of its points); the kept pose on all of
# them. A small object's part is settled whole: thinned, the LM-O holepuncher came out turned
FIT_THIN_M = 0.01
# the model surface samples the views judge a pose by: 500 in many views (the robustness cases
# as right as with 1000, in 0.84 times the time), 1000 in one (with 500 the LM-O frame's eggbox
# and holepuncher came out turned and the can was refused, from ground-truth boxes)
KEY_SAMPLES = 500
ONE_VIEW_KEY_SAMPLES = 1000
START_APART_M, START_APART_DEG = 0.01, 10.0  # starts nearer than this (model centre, turn) climb as one


def _near_pose(A: np.ndarray, B: np.ndarray, centre: np.ndarray) -> bool:
    """Whether two poses put the model's centre within START_APART_M and differ by a turn under
    START_APART_DEG."""
    if np.linalg.norm((A[:3, :3] - B[:3, :3]) @ centre + A[:3, 3] - B[:3, 3]) >= START_APART_M:
        return False
    cos = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return bool(cos > np.cos(np.radians(START_APART_DEG)))


def _climb(judge: ViewAgreement, T: np.ndarray, key: float, axes: np.ndarray, centre: np.ndarray, pivot: np.ndarray,
           steps: tuple[tuple[float, float], ...] = ((0.04, 20.0), (0.02, 10.0), (0.01, 5.0), (0.005, 2.5)), rounds: int = 6) -> tuple[np.ndarray, float]:
    """A pattern search of the views' key around a pose: shifts along the model's principal axes,
    turns about them through the model's centre and through `pivot` (the seen part's centre, a
    world point: turning there keeps what was seen in place), the best move taken while it
    helps, then smaller moves. Loose boxes leave a flat or long object's pose free to slide or
    swing where the search put it. Compiled whole (_climb_kernel): one call, free of the GIL,
    per climb."""
    T, key = _climb_kernel(*judge.kernel_args(), np.ascontiguousarray(T, np.float64), float(key), np.ascontiguousarray(axes, np.float64),
                           np.ascontiguousarray(centre, np.float64), np.ascontiguousarray(pivot, np.float64), np.array(steps, np.float64).reshape(-1, 2),
                           int(rounds))
    return T, float(key)


@njit(cache=True, nogil=True, error_model="numpy")
def _climb_kernel(points: np.ndarray, normals: np.ndarray, T_cw: np.ndarray, K: np.ndarray, depth: np.ndarray, has_box: np.ndarray,
                  boxes: np.ndarray, visible_tol: float, surface_tol: float, T_region_world: np.ndarray, walls: np.ndarray,
                  T0: np.ndarray, key0: float, axes: np.ndarray, centre: np.ndarray, pivot: np.ndarray, steps: np.ndarray,
                  rounds: int) -> tuple[np.ndarray, float]:
    """_climb's search: per step (shift m, turn deg), up to `rounds` rounds of the 18 moves (a
    shift either way along each axis, a turn either way about each axis through the centre and
    through the pivot), the best (the first of equals) taken while it raises the key by more
    than 1e-6. A turn by angle t about the unit axis a is Rodrigues' rotation."""
    T = T0.copy()
    key = key0
    trial, best = np.empty((4, 4)), np.empty((4, 4))
    a, c = np.empty(3), np.empty(3)
    R = np.empty((3, 3))
    for s in range(steps.shape[0]):
        shift, turn = steps[s, 0], np.radians(steps[s, 1])
        for _ in range(rounds):
            best_key = -np.inf
            for j in range(9):
                for r in range(3):
                    a[r] = T[r, 0] * axes[0, j % 3] + T[r, 1] * axes[1, j % 3] + T[r, 2] * axes[2, j % 3]
                for sg in (1.0, -1.0):
                    trial[:, :] = T
                    if j < 3:
                        for r in range(3):
                            trial[r, 3] = T[r, 3] + sg * shift * a[r]
                    else:
                        th = sg * turn
                        ct, st = np.cos(th), np.sin(th)
                        for r in range(3):
                            for q in range(3):
                                R[r, q] = (1.0 - ct) * a[r] * a[q] + (ct if r == q else 0.0)
                        R[0, 1] -= st * a[2]
                        R[0, 2] += st * a[1]
                        R[1, 0] += st * a[2]
                        R[1, 2] -= st * a[0]
                        R[2, 0] -= st * a[1]
                        R[2, 1] += st * a[0]
                        if j < 6:
                            for r in range(3):
                                c[r] = T[r, 0] * centre[0] + T[r, 1] * centre[1] + T[r, 2] * centre[2] + T[r, 3]
                        else:
                            c[:] = pivot
                        for r in range(3):  # [R, c - R c] @ T
                            for q in range(3):
                                trial[r, q] = R[r, 0] * T[0, q] + R[r, 1] * T[1, q] + R[r, 2] * T[2, q]
                            trial[r, 3] = R[r, 0] * (T[0, 3] - c[0]) + R[r, 1] * (T[1, 3] - c[1]) + R[r, 2] * (T[2, 3] - c[2]) + c[r]
                    sa, vi, iou, wl = _agreement(points, normals, T_cw, K, depth, has_box, boxes, trial, visible_tol, surface_tol,
                                                 T_region_world, walls)
                    k = sa - vi + iou - wl
                    if k > best_key:
                        best_key = k
                        best[:, :] = trial
            if best_key <= key + 1e-6:
                break
            T[:, :] = best
            key = best_key
    return T, key


def _refined_search(reg: Registration, views: dict[int, View], boxes: dict[int, list[Box]], parts: list[np.ndarray],
                    params: RegisterParams, env: Environment, projected: Any, free_space: Any,
                    threads: int = 1) -> tuple[np.ndarray, int, dict[int, Projection], np.ndarray]:
    """Every cloud part registered (SEARCH_SEEDS draws each, ONE_VIEW_SEEDS when one view holds
    its boxes); every candidate pose of those searches, and each turned half a turn about each model
    axis, judged against the views (ViewAgreement: surface agreement less depth violation); the best
    SEARCH_KEEP (ONE_VIEW_KEEP) that lie apart moved by a pattern search of that key (_climb), the
    best of those turned again and climbed, and the one the views agree with most kept among
    those that some cloud part lies on. The views judge, not the cloud: a loose box's cloud
    holds clutter that a wrong pose may fit better than the right one; the cloud only vetoes a
    pose that floats free of it. `threads`: the hypotheses' fits and the
    candidates' climbs, each independent of the others, run on this many threads (the same
    result on any number: the work is split, never its order of sums).
    Returns the pose, its segment's size, its projections and the part it came from."""
    from factory.backends.register.cloud import consistency

    box_geo = geometry(views, boxes)
    m = reg.model
    c = m.points.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov((m.points - c).T))  # the model's principal axes
    one_view = sum(1 for bs in boxes.values() if bs) == 1
    judge = ViewAgreement(m, views, boxes, params, samples=ONE_VIEW_KEY_SAMPLES if one_view else KEY_SAMPLES, env=env)

    def near(T: np.ndarray) -> np.ndarray:
        """The scene around a posed object; without a known surface (crop none) only what its boxes hold."""
        scene = scene_near(views, env, T[:3, :3] @ c + T[:3, 3], m.diameter_m / 2 + SEGMENT_RADIUS_M + 0.01, voxel_m=params.voxel_m / 2)
        if env.T_world_region is None and len(scene):
            scene = scene[consistency(scene, box_geo) >= 0.5]
        return scene

    cands: list[tuple[float, int, np.ndarray, int]] = []  # (key, order, pose, part)
    seeds, keep = (ONE_VIEW_SEEDS, ONE_VIEW_KEEP) if one_view else (SEARCH_SEEDS, SEARCH_KEEP)
    turns = _half_turns(c, axes)
    usable = [p for p in parts if len(p) >= params.min_points]
    # every draw holds the same PCA hypotheses: each is judged, fitted and turned once per part
    keys: dict[bytes, float] = {}
    turned: dict[tuple[int, bytes], list[tuple[float, np.ndarray]]] = {}  # a hypothesis' candidates, once per part

    def key_of(T_model_world: np.ndarray) -> float:
        b = T_model_world.tobytes()
        if b not in keys:
            keys[b] = judge.key(invert(T_model_world))
        return keys[b]

    def candidates(part: np.ndarray, T0: np.ndarray) -> list[tuple[float, np.ndarray]]:
        out = []
        for f in turns:  # each turned pose settled on its part's final correspondences: reruns agree exactly
            T = invert(reg.settle(part, invert(T0 @ f))) if f is not turns[0] else T0
            out.append((judge.key(T), T))
        return out

    # the fits, in any order on the threads; each fills its hypothesis' slot in `drawn`, which keeps the search's order
    fits: list[tuple[list[tuple[float, np.ndarray]], np.ndarray, Any, np.ndarray]] = []  # (slot, points to settle on, prepared cloud, T_model_world)
    drawn: list[tuple[int, list[tuple[float, np.ndarray]]]] = []  # (part, its candidates)
    fitted: list[Callable[[], list[Any]]] = []  # each part's fits, started on the threads once known: the next part's
    # FPFH and hypotheses, which hold the GIL, go on meanwhile
    for k, part in enumerate(usable):
        first = len(fits)
        prepared = reg.prepare(part, workers=threads) if params.method == "lcp-hypotheses" else None
        pts = part[first_per_voxel(part, FIT_THIN_M)] if len(part) > POLISH_POINTS else part  # what its candidates settle on
        for i in range(seeds):  # global registration is a random search: more than one draw, the views decide
            if prepared is not None:  # its many hypotheses judged by the views before any ICP
                src, hyps = prepared.src, reg.hypotheses(prepared, params.seed + i, HYPOTHESES_JUDGED)
                new = list({T.tobytes(): T for T in hyps if T.tobytes() not in keys}.values())
                keys.update(zip((T.tobytes() for T in new), _map(lambda T: judge.key(invert(T)), new, threads)))
                hyps.sort(key=lambda T: -key_of(T))
                for T in hyps[:HYPOTHESES_FITTED]:
                    h = (k, T.tobytes())
                    if h not in turned:
                        turned[h] = []
                        fits.append((turned[h], pts, src, T))
                    drawn.append((k, turned[h]))
            else:  # open3d's global registration draws from its one process-wide generator: in order, on this thread
                fit = reg.run(part, params.method, params.seed + i, free_space)
                drawn.append((k, [c for T0 in [fit.T_world_obj, *(invert(reg.settle(part, invert(T))) for T in fit.coarse)]
                                  for c in candidates(part, T0)]))
        fitted.append(started(lambda f: candidates(f[1], invert(reg.polish(f[2], f[1], f[3]))), fits[first:], threads))
    for (slot, *_), out in zip(fits, [c for done in fitted for c in done()]):
        slot.extend(out)
    for k, found in drawn:
        cands += [(key, len(cands) + j, Tt, k) for j, (key, Tt) in enumerate(found)]
    assert cands
    cands.sort(key=lambda x: (-x[0], x[1]))
    # the best `keep` starts that lie apart: a start near a better one climbs to the same pose
    starts: list[tuple[float, int, np.ndarray, int]] = []
    for key0, order, T0, k in cands:
        if len(starts) == keep:
            break
        if not any(_near_pose(T0, P, c) for _, _, P, _ in starts):
            starts.append((key0, order, T0, k))

    # The climbed pose is final: fitting it again by ICP to the scene points near it never raised
    # the views' key over the robustness benchmark's 454 climbed candidates (the scene near a pose
    # holds its neighbours too), and cost a third of the search (docs/results/labelling.md)
    def climbed(start: tuple[float, int, np.ndarray, int]) -> tuple[tuple[bool, float, int], np.ndarray, list[float]]:
        """The start climbed, ranked by (supported, key, -order): a pose that no cloud part lies
        on (its LCP below the verdict's minimum) loses to any that one does, whatever the views'
        key says (over the chenille pack's sensor holes a pose in empty space can out-score it)."""
        key0, order, T0, k = start
        T, key = _climb(judge, T0, key0, axes, c, usable[k].mean(axis=0))
        lcps = [reg.score(p, invert(T))[0] for p in usable]
        return (max(lcps) >= params.min_lcp_refined, key, -order), T, lcps

    best = max(_map(climbed, starts, threads), key=lambda r: r[0])  # the first of equals
    # the best pose turned half a turn about each model axis, settled and climbed too, in its
    # rank's order (a tie keeps it): a flip that no start reached (a mug of a reality pile upside
    # down, its key 1.77 against the right pose's 1.84, whenever four or five hypotheses a draw
    # were fitted instead of three or six)
    (_, _, neg_order), T_best, lcps = best
    k = int(np.argmax(lcps))  # the part it explains best

    def flipped(f: np.ndarray) -> tuple[tuple[bool, float, int], np.ndarray, list[float]]:
        Tf = invert(reg.settle(usable[k], invert(T_best @ f)))
        return climbed((judge.key(Tf), -neg_order, Tf, k))

    best = max([best, *_map(flipped, turns[1:], threads)], key=lambda r: r[0])
    _, T, lcps = best
    # the cloud part the pose explains best (it may have slid off the part it came from), and the
    # pose settled on it where the views like that as well
    k = int(np.argmax(lcps))
    T_settled = invert(reg.settle(usable[k], invert(T)))
    if judge.key(T_settled) >= best[0][1] - SETTLE_SLACK:
        T = T_settled
    return T, len(segment(reg, T, near(T), SEGMENT_RADIUS_M)), projected(T), usable[k]


def register_object(class_name: str, class_id: int, reg: Registration, caster: Caster, views: dict[int, View],
                    boxes: dict[int, list[Box]], parts: list[np.ndarray], stats: CloudStats | None, params: RegisterParams,
                    env: Environment | None = None, threads: int = 1) -> ObjectResult:
    """Register one object's cloud and judge the pose. `parts`: the cloud's clusters, largest
    first (and the boxes' cores). With `params.refine`, the pose is searched for by the views
    (`env`: surface bounds, background scan, walls), so that neither a loose box's clutter nor a
    neighbour's cluster holds it (_refined_search, on `threads` threads), and judged by the views
    with its boxes taken as loose; a pose seen in one view alone is judged more strictly
    (_verdict). Projections only when the pose is accepted."""
    cloud = parts[0]
    t0 = time.perf_counter()
    res = ObjectResult(class_name, class_id, False, "", views_with_box=sum(1 for i in views if boxes.get(i)), cloud=cloud, stats=stats,
                       boxes={i: list(bs) for i, bs in boxes.items() if bs})
    if not res.views_with_box:
        res.reason = "no box in any view"
        return res
    if len(res.cloud) < params.min_points:
        res.reason = f"cloud of {len(res.cloud)} points < {params.min_points}"
        res.seconds = time.perf_counter() - t0
        return res
    geo = geometry(views, {})
    free_space = lambda pts: free_space_violation(pts, geo, params.visible_tol_m)  # noqa: E731

    def projected(T: np.ndarray) -> dict[int, Projection]:  # the views on the threads (the casts are compiled, free of the GIL)
        return dict(zip(views, _map(lambda v: project(caster, v.K, v.T_world_cam, T, v.depth_m if v.occlusion_m is None else v.occlusion_m,
                                                      params.visible_tol_m), list(views.values()), threads)))

    res.refined = params.refine
    if res.refined:
        T, res.segment_points, projections, res.cloud = _refined_search(reg, views, boxes, parts, params, env or Environment(),
                                                                         projected, free_space, threads)
        res.lcp, res.rmse_m = reg.score(res.cloud, invert(T))
        res.segment_inside = extent_share(res.cloud, reg.model.points, T, SEGMENT_MARGIN_M)
        # and of the points no views carve away: one view's stray points off the object's side
        # count against the right model in the first (_verdict takes either)
        kept = res.cloud[~seen_through(res.cloud, geo, params.visible_tol_m)]
        res.segment_inside_carved = extent_share(kept, reg.model.points, T, SEGMENT_MARGIN_M)
    else:  # one view: the pose of the box's cloud, judged with the box as it is
        fit = reg.run(res.cloud, params.method, params.seed, free_space)
        T, res.lcp, res.rmse_m = fit.T_world_obj, fit.lcp, fit.rmse_m
        projections = projected(T)
    res.T_world_obj = T
    res.wall_share = float(beyond_walls(transform_points(T, reg.model.points), env or Environment()).mean())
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
        win = pr.slices()  # the pixels that hold its hits
        z = pr.depth_m[win]
        near = pr.visible[win] & (z < zbuf[win])
        mask[win][near] = k + 1
        zbuf[win][near] = z[near]
    for k, r in enumerate(accepted):
        pr = r.projections[view.index]
        assert r.T_world_obj is not None
        T_cam_obj = invert(view.T_world_cam) @ r.T_world_obj
        win = pr.slices()
        own = mask[win] == k + 1
        n_vis = int(own.sum())
        o = lab.objects.add(instance_id=k + 1, class_name=r.class_name, class_id=r.class_id, visib_fract=n_vis / pr.px_all if pr.px_all else 0.0,
                            px_count_all=pr.px_all, R_cam_obj=T_cam_obj[:3, :3].reshape(-1).tolist(),
                            t_cam_obj_mm=(T_cam_obj[:3, 3] * 1000.0).tolist(), in_view=pr.amodal_box is not None)
        if pr.amodal_box is not None:
            o.amodal_box.x1, o.amodal_box.y1, o.amodal_box.x2, o.amodal_box.y2 = pr.amodal_box
        if pr.amodal_box_unclipped is not None:  # BOP's bbox_obj
            u = o.amodal_box_unclipped
            u.x1, u.y1, u.x2, u.y2 = pr.amodal_box_unclipped
        ys, xs = np.nonzero(own)
        if n_vis >= params.min_visible_px:
            x0, y0 = win[1].start or 0, win[0].start or 0
            o.px_count_visib = n_vis
            o.visible_box.x1, o.visible_box.y1 = float(x0 + xs.min()), float(y0 + ys.min())
            o.visible_box.x2, o.visible_box.y2 = float(x0 + xs.max() + 1), float(y0 + ys.max() + 1)
        o.low_visibility = n_vis < params.min_visible_px
    for r in results:  # seen but not labelled: neither an object nor background to a detector trained on this view
        if not r.accepted:
            for b in r.boxes.get(view.index, []):
                lab.ignore.add(x1=b[0], y1=b[1], x2=b[2], y2=b[3])
    return lab, mask
