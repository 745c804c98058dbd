"""Per-object clouds from multi-view RGB-D: back-project the depth inside each kept box, fuse
the views in the world frame, and clean the result with what is known of the environment."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from factory.backends.register.methods import to_pcd
from factory.backends.register.threads import pmap
from factory.geometry.camera import pixel_index, project_points
from factory.geometry.registration import Box, ViewGeometry, box_depth_points
from factory.geometry.transforms import invert, transform_points


@dataclass(frozen=True)
class Environment:
    """Where objects can be, in the world frame of the capture."""

    T_world_region: np.ndarray | None = None  # the resting surface's frame (z up from its top)
    region_half_xy: tuple[float, float] | None = None  # objects lie over this part of the surface
    region_height_m: float = 0.5  # and below this height above it
    wall_inset_m: float = 0.005  # points this close to the region's sides are walls
    open_front_m: float = 0.0  # a shelf bin opens towards -y: objects may stick out this far
    floor_clearance_m: float = 0.008  # points this close above the surface are the surface
    walls: bool = False  # the region's sides and back are walls (a shelf bin, a tote): no object passes through them
    background_world: np.ndarray | None = None  # a scan of the empty surface (e.g. an APC bin)
    background_tol_m: float = 0.01

    @cached_property
    def background_tree(self) -> cKDTree:
        """The scan's k-d tree, built once: a capture's search asks it about every candidate's scene."""
        assert self.background_world is not None
        return cKDTree(self.background_world)


@dataclass(frozen=True)
class CloudStats:
    raw: int
    box_consistent: int
    in_region: int
    off_background: int
    final: int


def view_points(depth_m: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, boxes: list[Box], depth_span_m: float) -> np.ndarray:
    """World points of the depth-consistent segments inside `boxes` of one view."""
    parts = [box_depth_points(depth_m, K, b, depth_span_m) for b in boxes]
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    return transform_points(T_world_cam, pts) if len(pts) else pts


def fuse(views: list[ViewGeometry], depth_span_m: float, *, stride: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """All views' box segments in the world frame (every `stride`-th point), and per point the
    share of the views that see it that see it inside one of the boxes (its box consistency)."""
    pts = [view_points(g.depth_m, g.K, g.T_world_cam, list(g.boxes), depth_span_m)[::stride] for g in views if g.boxes]
    cloud = np.concatenate(pts) if pts else np.zeros((0, 3))
    return cloud, consistency(cloud, views)


@njit(cache=True, nogil=True, error_model="numpy")
def _view_votes(points: np.ndarray, T_cw: np.ndarray, K: np.ndarray, depth: np.ndarray, boxes: np.ndarray, tol: float,
                inside: np.ndarray, outside: np.ndarray) -> None:
    """One view's votes (box_consistency), point by point: a first pass free of branches (each
    point's depth and box coordinates, on vector units; a z <= 0 gives inf or nan there, not an
    error, and the second pass skips the point), then the pass that reads the depth."""
    h, w = depth.shape
    n = points.shape[0]
    zs, bus, bvs = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        a, b, c = points[i, 0], points[i, 1], points[i, 2]
        z = T_cw[2, 0] * a + T_cw[2, 1] * b + T_cw[2, 2] * c + T_cw[2, 3]
        x = T_cw[0, 0] * a + T_cw[0, 1] * b + T_cw[0, 2] * c + T_cw[0, 3]
        y = T_cw[1, 0] * a + T_cw[1, 1] * b + T_cw[1, 2] * c + T_cw[1, 3]
        zs[i] = z
        bus[i] = x / z * K[0, 0] + K[0, 2] + 0.5  # box coordinates (camera.in_box)
        bvs[i] = y / z * K[1, 1] + K[1, 2] + 0.5
    for i in range(n):
        z = zs[i]
        if not z > 1e-3:
            continue
        bu, bv = bus[i], bvs[i]
        u, v = np.floor(bu), np.floor(bv)  # the pixel it falls in (camera.pixel_index)
        if u < 0 or u >= w or v < 0 or v >= h:
            continue
        obs = np.float64(depth[int(v), int(u)])
        if not (obs > 0 and abs(obs - z) < tol):
            continue
        hit = False
        for k in range(boxes.shape[0]):
            if boxes[k, 0] <= bu < boxes[k, 2] and boxes[k, 1] <= bv < boxes[k, 3]:
                hit = True
                break
        if hit:
            inside[i] += 1
        else:
            outside[i] += 1


def box_consistency(points_world: np.ndarray, views: list[ViewGeometry], depth_tol_m: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Per point: (views that see it inside one of its class's boxes, views that see it outside
    every box, as `camera.in_box` judges). A view sees a point when it projects into the image
    and the observed depth there matches its depth; views where the class has no box do not
    vote (a missed detection is not evidence against). Compiled: the search asks it about the
    scene around every candidate pose."""
    inside = np.zeros(len(points_world), np.int64)
    outside = np.zeros(len(points_world), np.int64)
    pts = np.ascontiguousarray(points_world, np.float64)
    for g in views:
        if g.boxes:
            _view_votes(pts, np.ascontiguousarray(invert(g.T_world_cam), np.float64), np.asarray(g.K, np.float64),
                        np.ascontiguousarray(g.depth_m), np.array(g.boxes, np.float64).reshape(-1, 4), depth_tol_m, inside, outside)
    return inside, outside


def consistency(points_world: np.ndarray, views: list[ViewGeometry]) -> np.ndarray:
    if not len(points_world):
        return np.zeros(0)
    inside, outside = box_consistency(points_world, views)
    return inside / np.maximum(1, inside + outside)


def exclusive(clouds: dict[str, tuple[np.ndarray, np.ndarray]], views: dict[str, list[ViewGeometry]],
              min_consistency: float = 0.5, threads: int = 1) -> dict[str, np.ndarray]:
    """Each class keeps the points that agree with its boxes at least `min_consistency` of the
    time and at least as well as with any other class's boxes: where boxes overlap in every
    view (an object leaning over another), the point goes to the object that explains it best.
    The classes on `threads` threads."""
    def kept(c: str) -> np.ndarray:
        pts, own = clouds[c]
        keep = own >= min_consistency
        for d, geo in views.items():
            if d != c and keep.any():
                other = np.zeros(len(pts))
                other[keep] = consistency(pts[keep], geo)
                keep &= own >= other
        return pts[keep]

    return dict(zip(clouds, pmap(kept, list(clouds), threads)))


def in_region(points_world: np.ndarray, env: Environment) -> np.ndarray:
    keep = np.ones(len(points_world), bool)
    if env.T_world_region is None:
        return keep
    p = transform_points(invert(env.T_world_region), points_world)
    keep &= (p[:, 2] > env.floor_clearance_m) & (p[:, 2] < env.region_height_m)
    if env.region_half_xy is not None:
        hx, hy = env.region_half_xy
        keep &= (np.abs(p[:, 0]) < hx - env.wall_inset_m) & (p[:, 1] < hy - env.wall_inset_m) & (p[:, 1] > -hy - env.open_front_m)
    return keep


WALL_MARGIN_M = 0.02  # a real bin's walls may stand this far out of the configured ones (the APC bin's: 1-2 cm)


def wall_limits(env: Environment, margin_m: float = WALL_MARGIN_M) -> tuple[np.ndarray, np.ndarray] | None:
    """T_region_world and the limits (|x|, y) that a point in the region's frame passes the side
    or back walls beyond; None without walls."""
    if not env.walls or env.T_world_region is None or env.region_half_xy is None:
        return None
    return invert(env.T_world_region), np.array([h + margin_m for h in env.region_half_xy], np.float64)


def beyond_walls(points_world: np.ndarray, env: Environment, margin_m: float = WALL_MARGIN_M) -> np.ndarray:
    """Per point: beyond the region's side or back walls by more than `margin_m` (False for all
    without walls). The open front is not a wall, and the floor is not judged: its height is
    the configuration's nominal one, and the right APC poses reach 3.6 cm below it."""
    limits = wall_limits(env, margin_m)
    if limits is None or not len(points_world):
        return np.zeros(len(points_world), bool)
    T_region_world, (x, y) = limits
    p = transform_points(T_region_world, points_world)
    return (np.abs(p[:, 0]) > x) | (p[:, 1] > y)


def off_background(points_world: np.ndarray, env: Environment) -> np.ndarray:
    if env.background_world is None or not len(points_world):
        return np.ones(len(points_world), bool)
    d, _ = env.background_tree.query(points_world, distance_upper_bound=env.background_tol_m)
    return ~np.isfinite(d)


def clusters(points: np.ndarray, voxel_m: float, keep: int = 1, min_share: float = 0.25) -> list[np.ndarray]:
    """Voxel grid, statistical k-NN outlier removal, then the clusters (DBSCAN), largest first:
    up to `keep` of them, each at least `min_share` of the largest. A loose box's cloud holds its
    object and the clutter around it; the largest cluster need not be the object."""
    if len(points) < 10:
        return [points]
    pcd = to_pcd(points).voxel_down_sample(voxel_m)
    if len(pcd.points) >= 20:
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=16, std_ratio=2.0)
    pts = np.asarray(pcd.points)
    if len(pts) < 10:
        return [pts]
    labels = np.asarray(pcd.cluster_dbscan(eps=2.5 * voxel_m, min_points=4))
    if labels.max() < 0:
        return [pts]
    sizes = np.bincount(labels[labels >= 0])
    order = [int(k) for k in np.argsort(-sizes, kind="stable")[:keep] if sizes[k] >= min_share * sizes.max()]
    return [pts[labels == k] for k in order]


def finish(cloud: np.ndarray, env: Environment, *, voxel_m: float, raw: int, keep: int = 1) -> tuple[list[np.ndarray], CloudStats]:
    """An object's box-consistent points cleaned with the environment: surface bounds, the
    empty-surface scan, a voxel grid, k-NN outliers; its `keep` largest clusters, largest first."""
    n_consistent = len(cloud)
    cloud = cloud[in_region(cloud, env)]
    n_region = len(cloud)
    cloud = cloud[off_background(cloud, env)]
    n_bg = len(cloud)
    parts = clusters(cloud, voxel_m, keep)
    return parts, CloudStats(raw, n_consistent, n_region, n_bg, len(parts[0]))


def scan_spacing(points: np.ndarray) -> float:
    """A scan's typical point spacing: the median distance to the nearest other point (of up to
    2,000 points)."""
    if len(points) < 2:
        return 0.0
    return float(np.median(cKDTree(points).query(points[:: max(1, len(points) // 2000)], k=2)[0][:, 1]))


def occluding_depth(depth_m: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, background_world: np.ndarray,
                    spacing_m: float) -> np.ndarray:
    """One view's depth with the sensor's holes filled by the empty surface's scan drawn into it:
    where a shelf bin's lip hides part of an object and the sensor returned nothing there (dark
    or glancing surfaces), a label must not count that part visible. Each scan point is spread
    over the pixels its spacing (`scan_spacing`) covers at the scan's median distance (the scan is
    sparser than the image), the nearest winning."""
    from scipy.ndimage import minimum_filter

    h, w = depth_m.shape
    p = transform_points(invert(T_world_cam), background_world)
    p = p[p[:, 2] > 0.05]
    if len(p) < 2:
        return depth_m
    u, v = pixel_index(project_points(K, p)).T
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    scan = np.full((h, w), np.inf)
    np.minimum.at(scan, (v[ok], u[ok]), p[ok, 2])
    r = int(round(K[0, 0] * spacing_m / float(np.median(p[ok, 2])))) if ok.any() else 0
    if r > 0:
        scan = minimum_filter(scan, size=2 * r + 1)
    out = depth_m.copy()
    hole = (out <= 0) & np.isfinite(scan)
    out[hole] = scan[hole]
    return out
