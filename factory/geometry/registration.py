"""Registration math that needs no point-cloud library: pose errors, PCA frames, depth
segments inside boxes, and the views fused points are checked against."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, fields

import numpy as np

from factory.geometry.camera import backproject, pixel_index, project_points
from factory.geometry.transforms import invert, make_transform, rotation_angle_deg, transform_points

Box = tuple[float, float, float, float]
Boxes = dict[str, dict[int, list[Box]]]  # class -> view -> boxes (best first)

@dataclass(frozen=True)
class RegisterParams:
    method: str = "lcp-hypotheses"
    voxel_m: float = 0.005
    score_threshold: float = 0.5  # detections kept at or above this confidence
    min_points: int = 60  # a cloud smaller than this is not registered
    min_lcp: float = 0.5  # share of cloud points on the posed model surface
    max_rmse_m: float = 0.006
    max_depth_violation: float = 0.25  # share of model pixels in front of the observed surface
    min_box_agreement: float = 0.6  # mean IoU of projected visible boxes with the boxes used
    # The pose is searched for by the views (candidates from the cloud, moved by the views' key) and
    # judged by them, its boxes only as loosely as a detector's allow (backends.register.estimate):
    refine: bool = True
    min_lcp_refined: float = 0.3  # share of the box cloud's points on the posed model (a loose box holds clutter)
    min_surface_agreement: float = 0.35  # share of the model's visible pixels where the observed surface is the model's
    # with one view of the object nothing else corroborates the pose: its visible surface must be
    # the observed one nearly everywhere, and its box agree with the box used: at a right
    # detector box's IoU with its truth (0.5: the LM-O driller's box meets its truth at 0.53 and
    # its right pose that box at 0.55; the ape's cloud, which is the driller's, meets its box at 0.31)
    min_surface_agreement_one_view: float = 0.8
    min_box_agreement_one_view: float = 0.5
    min_box_inside: float = 0.5  # mean share of each projected visible box inside the box used
    min_segment_inside: float = 0.75  # share of the object's cloud inside the posed model's extent (2 cm margin)
    # or, of the cloud's points that the views do not carve away (seen_through), this share: one
    # view's stray points off an object's side count against the right model in the first
    min_segment_inside_carved: float = 0.95
    # share of the posed model beyond a bin's side or back walls by more than 2 cm (cloud.beyond_walls):
    # an object cannot pass through them, though the walls hide it there from every view
    max_wall_share: float = 0.05
    clusters: int = 3  # with refine: the cloud's largest clusters each registered, the best kept
    core: float = 0.6  # with refine: the cloud of the boxes' central parts (this share of width and height) registered too
    visible_tol_m: float = 0.02  # z-buffer test tolerance
    surface_tol_m: float = 0.01  # an observed depth this close to the model's is its surface
    min_visible_px: int = 80  # smaller visible parts get no box
    seed: int = 0
    background_cloud: str = ""  # a scan of the empty surface, e.g. an APC bin
    # its sha256: a worker with a session fetches it as an asset by this, never reading the path
    # (set by the pipeline from the file; "" in jobs of coordinators that sent the path alone)
    background_sha256: str = ""
    background_T_world: tuple[float, ...] = ()  # its pose in the capture's world frame (16, row-major); () = identity
    crop: str = "auto"  # surface | plane | none | auto (surface when the capture has camera poses)
    consensus: bool = True  # detector boxes: those that agree across views (False: the best per view)

    def to_json(self) -> str:
        return json.dumps({f.name: getattr(self, f.name) for f in fields(self)}, sort_keys=True)


METHODS = ("pca-icp", "ransac-fpfh-icp", "fgr-icp", "lcp-hypotheses")
SHA256 = re.compile(r"^[0-9a-f]{64}$")
CROPS = ("auto", "surface", "plane", "none")


def params_from_json(text: str) -> RegisterParams:
    """RegisterParams from JSON; ValueError names the field and value that are wrong."""
    raw = json.loads(text or "{}")
    if not isinstance(raw, dict):
        raise ValueError(f"register params must be a JSON object; got {text!r}")
    known = {f.name for f in fields(RegisterParams)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"unknown register params {unknown}; known: {sorted(known)}")
    if "background_T_world" in raw:
        raw["background_T_world"] = tuple(float(x) for x in raw["background_T_world"])
        if len(raw["background_T_world"]) not in (0, 16):
            raise ValueError(f"background_T_world: {len(raw['background_T_world'])} numbers; expected 16 (4x4 row-major)")
    p = RegisterParams(**raw)
    if p.method not in METHODS:
        raise ValueError(f"method: {p.method!r}; known: {', '.join(METHODS)}")
    if p.crop not in CROPS:
        raise ValueError(f"crop: {p.crop!r}; known: {', '.join(CROPS)}")
    if not isinstance(p.background_sha256, str) or not (p.background_sha256 == "" or SHA256.match(p.background_sha256)):
        raise ValueError(f"background_sha256: {p.background_sha256!r} must be 64 lowercase hex digits, or empty")
    if p.background_sha256 and not p.background_cloud:
        raise ValueError("background_sha256 names a scan but background_cloud is empty")
    if not isinstance(p.clusters, int) or p.clusters < 1:
        raise ValueError(f"clusters: {p.clusters!r} must be an integer >= 1")
    for name in ("voxel_m", "max_rmse_m", "visible_tol_m", "surface_tol_m"):
        if not getattr(p, name) > 0:
            raise ValueError(f"{name}: {getattr(p, name)} must be > 0")
    for name in ("score_threshold", "min_lcp", "max_depth_violation", "min_box_agreement", "min_lcp_refined", "min_surface_agreement",
                 "min_surface_agreement_one_view", "min_box_agreement_one_view", "min_box_inside", "min_segment_inside", "min_segment_inside_carved", "max_wall_share", "core"):
        if not 0.0 <= getattr(p, name) <= 1.0:
            raise ValueError(f"{name}: {getattr(p, name)} must lie in [0, 1]")
    return p


SUCCESS_ROT_DEG = 15.0


SUCCESS_TRANS_M = 0.05


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation nearest a 3x3 matrix (Frobenius norm): datasets' ground-truth rotations are
    not always orthonormal (LM-O's scene_gt.json: determinants up to 1.003)."""
    U, _, Vt = np.linalg.svd(R)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) between two poses, the rotations
    taken as their nearest rotations: against a matrix whose trace with the estimate passes 3 the
    angle's arccos would clip to 0 however far off the estimate is by a degree or two."""
    angle = rotation_angle_deg(nearest_rotation(T_est[:3, :3]), nearest_rotation(T_gt[:3, :3]))
    return angle, float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def pose_success(rot_deg: float, trans_m: float) -> bool:
    """The paper's criterion: under 15 degrees and 5 cm."""
    return rot_deg < SUCCESS_ROT_DEG and trans_m < SUCCESS_TRANS_M


def pca_frame(points: np.ndarray) -> np.ndarray:
    """T_world_pca: the centroid and principal axes (largest variance first), right-handed."""
    c = points.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((points - c).T))
    R = vecs[:, ::-1].copy()
    if np.linalg.det(R) < 0:
        R[:, 2] *= -1
    return make_transform(R, c)


def pca_alignments(cloud: np.ndarray, model: np.ndarray) -> list[np.ndarray]:
    """T_model_cloud candidates that align the principal axes of `cloud` with those of `model`:
    the four proper sign choices (a PCA axis has no direction)."""
    T_w_c, T_m_p = pca_frame(cloud), pca_frame(model)
    out = []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        flip = np.diag([sx, sy, sx * sy, 1.0])
        out.append(T_m_p @ flip @ invert(T_w_c))
    return out


def box_depth_points(depth_m: np.ndarray, K: np.ndarray, box: Box, depth_span_m: float,
                     mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points inside `box` whose depth lies in the segment nearest the camera that
    is consistent with an object `depth_span_m` deep: from the front of the box's central
    region to `depth_span_m` behind it. `mask` (optional) restricts the pixels further."""
    h, w = depth_m.shape
    x1, y1 = max(0, int(np.floor(box[0]))), max(0, int(np.floor(box[1])))
    x2, y2 = min(w, int(np.ceil(box[2]))), min(h, int(np.ceil(box[3])))
    if x2 <= x1 or y2 <= y1:
        return np.zeros((0, 3))
    d = depth_m[y1:y2, x1:x2]
    sel = d > 0
    if mask is not None:
        sel &= mask[y1:y2, x1:x2]
    bh, bw = d.shape
    core = sel[bh // 4: bh - bh // 4, bw // 4: bw - bw // 4]
    core_d = d[bh // 4: bh - bh // 4, bw // 4: bw - bw // 4][core]
    if core_d.size < 10:
        core_d = d[sel]
    if core_d.size < 10:
        return np.zeros((0, 3))
    front = float(np.percentile(core_d, 5))
    sel &= (d >= front - 0.01) & (d <= front + depth_span_m)
    v, u = np.nonzero(sel)
    z = d[v, u]
    u, v = u + x1, v + y1
    return backproject(K, u, v, z)


@dataclass(frozen=True)
class ViewGeometry:
    """What a fused point is checked against in one view."""

    K: np.ndarray
    T_world_cam: np.ndarray
    depth_m: np.ndarray
    boxes: tuple[Box, ...]  # this class's kept boxes in this view (may be empty)


def observed_depth(points_world: np.ndarray, g: ViewGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points in the camera frame, their pixels, whether they land in the image in front of the
    camera, and the depth the view observed there (0 where not)."""
    p = transform_points(invert(g.T_world_cam), points_world)
    front = p[:, 2] > 1e-3
    uv = np.full((len(p), 2), -1.0)
    uv[front] = project_points(g.K, p[front])
    h, w = g.depth_m.shape
    u, v = pixel_index(uv).T
    ok = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    obs = np.zeros(len(p))
    obs[ok] = g.depth_m[v[ok], u[ok]]
    return p, uv, ok, obs


def depth_violation(model_depth_m: np.ndarray, observed_depth_m: np.ndarray, tol_m: float) -> float:
    """Share of the model's rendered pixels (with an observed depth) where the model surface lies
    more than `tol_m` in front of what the sensor saw: free space the model would fill."""
    both = (model_depth_m > 0) & (observed_depth_m > 0)
    n = int(both.sum())
    if n == 0:
        return 0.0
    return float(((observed_depth_m[both] - model_depth_m[both]) > tol_m).sum() / n)


def extent_share(points_world: np.ndarray, model_points: np.ndarray, T_world_obj: np.ndarray, margin_m: float) -> float:
    """Share of an object's observed points (world) inside the posed model's extent: its
    bounding box in the model's principal frame, grown by `margin_m` on every side. A model of
    another shape explains a face of the object (LCP) but not where the rest of it was seen: a
    flat book on one face of a box leaves the box's top and sides outside its 1 cm thickness.
    Judged against the model, not the boxes; a loose box's clutter lowers it only as far as the
    clutter clusters with the object."""
    if not len(points_world) or not len(model_points):
        return 0.0
    c = model_points.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov((model_points - c).T))
    q_model = (model_points - c) @ axes
    lo, hi = q_model.min(axis=0) - margin_m, q_model.max(axis=0) + margin_m
    R, t = T_world_obj[:3, :3], T_world_obj[:3, 3]
    q = ((points_world - t) @ R - c) @ axes  # model frame, then its principal frame
    return float(np.all((q >= lo) & (q <= hi), axis=1).mean())


def fit_plane(points: np.ndarray, threshold_m: float, rng: np.random.Generator, hypotheses: int = 1000,
              sample: int = 20000) -> tuple[np.ndarray, float, int]:
    """The dominant plane (unit normal n, offset d: n.x + d = 0) by seeded RANSAC on a subsample,
    refined by least squares on its inliers; and how many points lie within `threshold_m`."""
    pts = points[rng.choice(len(points), size=min(sample, len(points)), replace=False)] if len(points) > sample else points
    tri = pts[rng.integers(0, len(pts), size=(hypotheses, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n, tri = n[ok] / norm[ok, None], tri[ok]
    d = -np.einsum("hi,hi->h", n, tri[:, 0])
    counts = (np.abs(pts @ n.T + d) < threshold_m).sum(axis=0)
    best = int(np.argmax(counts))
    normal, offset = n[best], float(d[best])
    for tol in (threshold_m, threshold_m / 2, threshold_m / 2):  # least squares on ever tighter inliers
        inl = pts[np.abs(pts @ normal + offset) < tol]
        c = inl.mean(axis=0)
        _, vecs = np.linalg.eigh(np.einsum("ni,nj->ij", inl - c, inl - c))
        normal = vecs[:, 0]
        offset = -float(normal @ c)
    return normal, offset, int((np.abs(points @ normal + offset) < threshold_m).sum())


def plane_frame(normal: np.ndarray, offset: float, towards: np.ndarray) -> np.ndarray:
    """T_world_plane: z along the plane normal, pointing to the side of `towards` (the cameras)."""
    if normal @ towards + offset < 0:
        normal, offset = -normal, -offset
    x = np.cross(normal, [1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.cross(normal, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    return make_transform(np.stack([x, np.cross(normal, x), normal], axis=1), -offset * normal)


def depth_votes(points_world: np.ndarray, views: list[ViewGeometry], tol_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the views that saw it (observed depth within `tol_m` of it) and the views that
    saw through it (observed depth more than `tol_m` behind it); views without depth there, or
    where something lies in front of it, vote neither way."""
    seen = np.zeros(len(points_world), np.int64)
    through = np.zeros(len(points_world), np.int64)
    for g in views:
        p, _, ok, obs = observed_depth(points_world, g)
        ok &= obs > 0
        seen += ok & (np.abs(obs - p[:, 2]) <= tol_m)
        through += ok & (obs > p[:, 2] + tol_m)
    return seen, through


def seen_through(points_world: np.ndarray, views: list[ViewGeometry], tol_m: float) -> np.ndarray:
    """Per observed point, whether the views carve it away: at least two of them saw through it,
    and more than saw it (depth_votes). A real surface is seen by most of the views it faces; a
    stray run of points that one view returned off the object's side (the APC tissue box's
    cloud has 17 cm of them) lies in space the other views looked through."""
    seen, through = depth_votes(points_world, views, tol_m)
    return (through >= 2) & (through > seen)


def free_space_violation(points_world: np.ndarray, views: list[ViewGeometry], tol_m: float) -> float:
    """Share of (posed model) points that some view saw through: they project into its image
    where the observed depth lies more than `tol_m` behind them."""
    return float((depth_votes(points_world, views, tol_m)[1] > 0).mean()) if len(points_world) else 0.0
