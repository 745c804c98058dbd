"""Per-object labels of one rendered view: boxes, visibility, pose in the camera frame.

Box convention (as COCO): pixel column i covers [i, i + 1); boxes are (x1, y1, x2, y2) in
those continuous coordinates. A projected point at OpenCV pixel coordinate u lies at u + 0.5.

Occlusion and truncation are counted apart: `visib_fract` (as BOP's) is the visible share of the
silhouette's pixels inside the image (occlusion alone); `truncation` is the share of the whole
silhouette (`px_count_full`, its pixels outside the image included) that falls outside the
image; `visib_fract_full` is the visible share of the whole silhouette (both together).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from factory.geometry.camera import project_points
from factory.geometry.transforms import invert, transform_points

OCCLUSION_ERODE_PX = 2  # ignore raster/renderer disagreement along silhouettes
# The silhouette outside the image is rasterised on at most this many images' worth of pixels
# (BOP renders a 3 x 3 canvas); a larger one (an object close to the camera) is rasterised
# coarser, every coarse pixel counting the image pixels it stands for.
FULL_SILHOUETTE_MAX_IMAGES = 9


@dataclass(frozen=True)
class ObjectViewLabel:
    instance_id: int
    class_name: str
    class_id: int
    amodal_box: tuple[float, float, float, float] | None
    visible_box: tuple[float, float, float, float] | None
    visib_fract: float
    px_count_visib: int
    px_count_all: int
    R_cam_obj: np.ndarray
    t_cam_obj_mm: np.ndarray
    low_visibility: bool
    in_view: bool
    # the amodal box unclipped (BOP's bbox_obj): may extend past the image; None behind the camera
    amodal_box_unclipped: tuple[float, float, float, float] | None = None
    px_count_full: int = 0  # the silhouette's pixels, those outside the image included
    truncation: float = 0.0  # share of px_count_full outside the image (1.0: none of it inside)
    visib_fract_full: float = 0.0  # px_count_visib / px_count_full: occlusion and truncation together


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return (float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1))


def unclipped_box(uv: np.ndarray) -> tuple[float, float, float, float] | None:
    """Bounds of projected points in box coordinates, wherever they fall; None for no points."""
    if len(uv) == 0:
        return None
    x1, y1 = uv.min(axis=0) + 0.5
    x2, y2 = uv.max(axis=0) + 0.5
    return (float(x1), float(y1), float(x2), float(y2))


def amodal_box(uv: np.ndarray, width: int, height: int) -> tuple[float, float, float, float] | None:
    """Bounds of projected points, clipped to the image; None when they miss it."""
    box = unclipped_box(uv)
    if box is None:
        return None
    x1, y1, x2, y2 = box
    x1, x2 = np.clip([x1, x2], 0, width)
    y1, y2 = np.clip([y1, y2], 0, height)
    if x2 <= x1 or y2 <= y1:
        return None
    return (float(x1), float(y1), float(x2), float(y2))


def rasterize(uv: np.ndarray, faces: np.ndarray, width: int, height: int, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Silhouette of a projected triangle mesh (faces whose vertices all project), as a
    height x width mask whose top-left pixel is `origin` (x, y) of the image."""
    mask = np.zeros((height, width), np.uint8)
    if len(faces):
        tris = np.round(uv[faces] * 16).astype(np.int32)  # 4 fractional bits
        if origin != (0, 0):  # an integer shift of fixed-point vertices rasterises the same pixels
            tris -= np.array(origin, np.int32) * 16
        # Every silhouette pixel of a closed surface is covered by faces of both orientations:
        # filling one orientation (the larger set, robust to flipped windings) is enough.
        e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
        area2 = e1[:, 0].astype(np.int64) * e2[:, 1] - e1[:, 1].astype(np.int64) * e2[:, 0]
        front, back = tris[area2 > 0], tris[area2 < 0]
        cv2.fillPoly(mask, front if len(front) >= len(back) else back, 1, lineType=cv2.LINE_8, shift=4)  # (N, 3, 2): N polygons
    return mask.astype(bool)


def raster_window(uv: np.ndarray, faces: np.ndarray, width: int, height: int, pad: int,
                  points: np.ndarray | None = None) -> tuple[int, int, int, int] | None:
    """The pixels (x0, y0, x1, y1) that can hold the silhouette of these faces, grown by pad and
    clipped to the image: rasterising and eroding there gives the same pixels as the whole
    image (outside it the silhouette is empty, and the image border stays the border).
    `points`: projected points that include every vertex of `faces` (e.g. all those in front
    of the camera), bounded instead of finding the faces' own vertices: a window at least as
    large, so the same pixels."""
    if not len(faces):
        return None
    pts = uv[np.unique(faces)] if points is None else points
    lo = np.floor(pts.min(axis=0)).astype(int) - pad - 1
    hi = np.ceil(pts.max(axis=0)).astype(int) + pad + 2
    x0, y0 = max(0, int(lo[0])), max(0, int(lo[1]))
    x1, y1 = min(width, int(hi[0])), min(height, int(hi[1]))
    return None if x1 <= x0 or y1 <= y0 else (x0, y0, x1, y1)


def outside_px(uv: np.ndarray, faces: np.ndarray, points: np.ndarray, width: int, height: int,
               max_px: int | None = None) -> int:
    """Pixels of the silhouette of these faces that fall outside the width x height image: the
    silhouette rasterised over its own bounds (`points`, as in `raster_window`), in steps of
    s x s image pixels where those bounds hold more than `max_px` pixels (default
    FULL_SILHOUETTE_MAX_IMAGES images), each coarse pixel counting its image pixels outside."""
    if not len(faces) or not len(points):
        return 0
    lo = np.floor(points.min(axis=0)).astype(int) - 1
    hi = np.ceil(points.max(axis=0)).astype(int) + 2
    if lo[0] >= 0 and lo[1] >= 0 and hi[0] <= width and hi[1] <= height:
        return 0  # bounds inside the image: nothing outside
    limit = max_px if max_px is not None else FULL_SILHOUETTE_MAX_IMAGES * width * height
    span = (hi - lo).astype(float)
    step = max(1, int(np.ceil(np.sqrt(span[0] * span[1] / limit))))
    lo = (lo // step) * step  # coarse pixels aligned with the image's pixels
    n = (hi - lo + step - 1) // step
    uv_step = uv if step == 1 else (uv + 0.5) / step - 0.5  # coarse pixel g spans image pixels [g * step, (g + 1) * step)
    raster = rasterize(uv_step, faces, int(n[0]), int(n[1]), (int(lo[0] // step), int(lo[1] // step)))
    start_x, start_y = lo[0] + step * np.arange(n[0]), lo[1] + step * np.arange(n[1])
    in_x = np.clip(np.minimum(start_x + step, width) - np.maximum(start_x, 0), 0, None)  # image columns per coarse column
    in_y = np.clip(np.minimum(start_y + step, height) - np.maximum(start_y, 0), 0, None)
    cols, rows = np.flatnonzero(in_x), np.flatnonzero(in_y)  # the coarse pixels over the image
    inside = 0
    if len(cols) and len(rows):
        over = raster[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].astype(np.int64)
        inside = int(in_y[rows[0]:rows[-1] + 1] @ over @ in_x[cols[0]:cols[-1] + 1])
    return step * step * int(np.count_nonzero(raster)) - inside


def project_mesh(vertices: np.ndarray, faces: np.ndarray, T_cam_obj: np.ndarray, K: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(uv of vertices in front of the camera, faces fully in front, all uv)."""
    pc = transform_points(T_cam_obj, vertices)
    front = pc[:, 2] > near
    uv = np.full((len(pc), 2), np.nan)
    uv[front] = project_points(K, pc[front])
    ok_faces = faces[front[faces].all(axis=1)]
    return uv[front], ok_faces, uv


def label_object(
    *,
    instance_id: int,
    class_name: str,
    class_id: int,
    vertices: np.ndarray,
    faces: np.ndarray,
    T_world_obj: np.ndarray,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    near: float,
    seg: np.ndarray,
    body: int,
    min_visible_fraction: float,
    min_visible_px: int,
    raster_mesh: tuple[np.ndarray, np.ndarray] | None = None,
    extremes: np.ndarray | None = None,
) -> ObjectViewLabel:
    """Labels of one object, from its mesh and the renderer's segmentation (body ids, -1 = none).
    `raster_mesh`: a decimated model (factory.scene.meshes.label_raster_mesh) whose silhouette stands
    in for the model's when counting occluded pixels (the visible fraction); the amodal box and
    the visible mask always come from the model and the segmentation. `extremes`: the model's
    convex-hull vertices (factory.scene.meshes.extreme_vertices); the amodal box is taken from them
    alone when they are all in front of the camera (the same box)."""
    T_cam_obj = invert(T_world_cam) @ T_world_obj
    decimated = raster_mesh is not None and raster_mesh[1] is not faces
    # with a decimated raster the model's faces are never rasterised: only its vertices are projected
    uv_front = None
    if decimated and extremes is not None:
        uv_hull, _, _ = project_mesh(extremes, faces[:0], T_cam_obj, K, near)
        uv_front = uv_hull if len(uv_hull) == len(extremes) else None
    if uv_front is None:
        uv_front, ok_faces, uv_all = project_mesh(vertices, faces[:0] if decimated else faces, T_cam_obj, K, near)
    if decimated:
        r_front, r_faces, r_all = project_mesh(raster_mesh[0], raster_mesh[1], T_cam_obj, K, near)
    else:
        r_front, r_faces, r_all = uv_front, ok_faces, uv_all
    box_a = amodal_box(uv_front, width, height)
    visible = seg == body
    n_vis = int(visible.sum())
    occluded = inside = 0
    window = raster_window(r_all, r_faces, width, height, OCCLUSION_ERODE_PX, r_front) if box_a is not None else None
    if window is not None:
        x0, y0, x1, y1 = window
        raster = rasterize(r_all, r_faces, x1 - x0, y1 - y0, (x0, y0))
        inside = int(raster.sum())
        kernel = np.ones((2 * OCCLUSION_ERODE_PX + 1,) * 2, np.uint8)
        core = cv2.erode(raster.astype(np.uint8), kernel).astype(bool)
        s = seg[y0:y1, x0:x1]
        occluded = int((core & (s >= 0) & (s != body)).sum())
    total = n_vis + occluded
    fract = n_vis / total if total else 0.0
    # truncation from the silhouette alone (occluders leave it as it is); px_count_full adds the
    # pixels outside to those counted inside, so that it holds every visible pixel
    outside = outside_px(r_all, r_faces, r_front, width, height)
    full = total + outside
    truncation = outside / (inside + outside) if inside + outside else (0.0 if box_a is not None else 1.0)
    return ObjectViewLabel(
        instance_id=instance_id,
        class_name=class_name,
        class_id=class_id,
        amodal_box=box_a,
        visible_box=mask_box(visible),
        visib_fract=float(fract),
        px_count_visib=n_vis,
        px_count_all=total,
        R_cam_obj=T_cam_obj[:3, :3].copy(),
        t_cam_obj_mm=T_cam_obj[:3, 3] * 1000.0,
        low_visibility=bool(fract < min_visible_fraction or n_vis < min_visible_px),
        in_view=box_a is not None,
        amodal_box_unclipped=unclipped_box(uv_front),
        px_count_full=full,
        truncation=float(truncation),
        visib_fract_full=n_vis / full if full else 0.0,
    )


def box_iou(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def match_boxes(truth: list[tuple[str, tuple[float, float, float, float]]],
                found: list[tuple[str, tuple[float, float, float, float]]], min_iou: float = 0.0) -> list[tuple[int, int, float]]:
    """One-to-one matching of (class, box) pairs of the same class, the highest IoU first:
    (truth index, found index, IoU) for every pair matched with IoU above `min_iou`. Two instances
    of a class in one view each find their own label."""
    pairs = sorted(((box_iou(t, f), i, j) for i, (tc, t) in enumerate(truth) for j, (fc, f) in enumerate(found) if tc == fc),
                   key=lambda x: (-x[0], x[1], x[2]))
    used_t, used_f, out = set(), set(), []
    for iou, i, j in pairs:
        if iou > min_iou and i not in used_t and j not in used_f:
            used_t.add(i)
            used_f.add(j)
            out.append((i, j, iou))
    return sorted(out)
