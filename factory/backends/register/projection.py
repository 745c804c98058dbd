"""Accepted poses back into every view: the posed model ray-cast into the camera (each pixel's
ray against every triangle that can hold it, compiled: free of the GIL, so that a pose's views
project on the worker's threads), its amodal box from the silhouette, its visible mask by a
z-buffer test against the observed depth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from factory.backends.register.methods import Model
from factory.geometry.camera import project_points
from factory.geometry.labels import amodal_box, unclipped_box
from factory.geometry.transforms import invert, transform_points


@dataclass(frozen=True)
class Projection:
    depth_m: np.ndarray  # model depth per pixel, 0 where the model is not hit
    visible: np.ndarray  # bool: model pixels not hidden behind the observed surface
    amodal_box: tuple[float, float, float, float] | None
    visible_box: tuple[float, float, float, float] | None
    px_all: int
    px_visible: int
    amodal_box_unclipped: tuple[float, float, float, float] | None = None  # the whole projection, past the image's edges too
    window: tuple[int, int, int, int] | None = None  # (x1, y1, x2, y2): pixels that hold every hit; None: the whole image

    def slices(self) -> tuple[slice, slice]:
        """The window as an image's (rows, columns): what a per-pixel sum over the model's
        hits need look at."""
        if self.window is None:
            return slice(None), slice(None)
        x1, y1, x2, y2 = self.window
        return slice(y1, y2), slice(x1, x2)

    @property
    def visib_fract(self) -> float:
        return self.px_visible / self.px_all if self.px_all else 0.0


class Caster:
    """Ray-casts one model (model frame) from any camera pose."""

    def __init__(self, model: Model) -> None:
        self.model = model
        self.vertices = np.ascontiguousarray(model.vertices, np.float64)
        self.faces = np.ascontiguousarray(model.faces, np.int64)

    def depth(self, K: np.ndarray, T_cam_obj: np.ndarray, width: int, height: int) -> np.ndarray:
        """Model depth (metres along the optical axis) per pixel; 0 = background. Pixel (u, v)'s
        ray is the one through the image point (u, v), as `camera.backproject` takes it."""
        return self.cast(K, T_cam_obj, width, height)[0]

    def cast(self, K: np.ndarray, T_cam_obj: np.ndarray, width: int,
             height: int) -> tuple[np.ndarray, tuple[int, int, int, int] | None, np.ndarray]:
        """`depth`, the window cast (x1, y1, x2, y2: the amodal box's pixels; None when the model
        misses the image), and the projections of the vertices in front of the camera."""
        out = np.zeros((height, width), np.float32)
        v_cam = transform_points(T_cam_obj, self.vertices)
        front = v_cam[:, 2] > 1e-3
        uv = project_points(K, v_cam[front]) if front.any() else np.zeros((0, 2))
        box = amodal_box(uv, width, height)
        if box is None:
            return out, None, uv
        window = int(box[0]), int(box[1]), int(np.ceil(box[2])), int(np.ceil(box[3]))
        _cast(np.ascontiguousarray(v_cam), self.faces, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), *window, out)
        return out, window, uv


@njit(cache=True, nogil=True, error_model="numpy")
def _cast(v: np.ndarray, faces: np.ndarray, fx: float, fy: float, cx: float, cy: float, x1: int, y1: int, x2: int, y2: int,
          out: np.ndarray) -> None:
    """The nearest hit (its depth: the rays' directions have unit z) of each pixel's ray in the
    window [x1, x2) x [y1, y2) on the camera-frame triangles, into `out` (0: none). Moller and
    Trumbore's test with what does not depend on the ray taken out of the pixel loop; a triangle
    whose corners all lie in front of the camera is tried only at the pixels its projection
    covers (most of a fine mesh's cover none), any other at the whole window."""
    n = v.shape[0]
    pu, pv = np.empty(n), np.empty(n)
    ahead = np.empty(n, np.bool_)
    for i in range(n):
        ahead[i] = v[i, 2] > 1e-9
        if ahead[i]:
            pu[i], pv[i] = fx * v[i, 0] / v[i, 2] + cx, fy * v[i, 1] / v[i, 2] + cy
    for f in range(faces.shape[0]):
        ia, ib, ic = faces[f, 0], faces[f, 1], faces[f, 2]
        u0, u1, v0, v1 = x1, x2 - 1, y1, y2 - 1
        if ahead[ia] and ahead[ib] and ahead[ic]:
            u0 = max(u0, int(np.ceil(min(pu[ia], pu[ib], pu[ic]))))
            u1 = min(u1, int(np.floor(max(pu[ia], pu[ib], pu[ic]))))
            if u1 < u0:
                continue
            v0 = max(v0, int(np.ceil(min(pv[ia], pv[ib], pv[ic]))))
            v1 = min(v1, int(np.floor(max(pv[ia], pv[ib], pv[ic]))))
            if v1 < v0:
                continue
        ax, ay, az = v[ia, 0], v[ia, 1], v[ia, 2]
        e1x, e1y, e1z = v[ib, 0] - ax, v[ib, 1] - ay, v[ib, 2] - az
        e2x, e2y, e2z = v[ic, 0] - ax, v[ic, 1] - ay, v[ic, 2] - az
        sx, sy, sz = -ax, -ay, -az  # the ray's origin (the camera) less corner a
        nx, ny, nz = e2y * e1z - e2z * e1y, e2z * e1x - e2x * e1z, e2x * e1y - e2y * e1x  # e2 x e1: det = d . n
        gx, gy, gz = e2y * sz - e2z * sy, e2z * sx - e2x * sz, e2x * sy - e2y * sx  # e2 x s: the first barycentric's numerator
        qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x  # s x e1: the second's and the distance's
        tq = e2x * qx + e2y * qy + e2z * qz
        for r in range(v0, v1 + 1):
            dy = (r - cy) / fy
            for c in range(u0, u1 + 1):
                dx = (c - cx) / fx
                det = dx * nx + dy * ny + nz
                if det == 0.0:
                    continue
                inv = 1.0 / det
                b1 = (dx * gx + dy * gy + gz) * inv
                if b1 < 0.0 or b1 > 1.0:
                    continue
                b2 = (dx * qx + dy * qy + qz) * inv
                if b2 < 0.0 or b1 + b2 > 1.0:
                    continue
                t = tq * inv
                if t > 0.0 and (out[r, c] == 0.0 or t < out[r, c]):
                    out[r, c] = t


def project(caster: Caster, K: np.ndarray, T_world_cam: np.ndarray, T_world_obj: np.ndarray, observed_m: np.ndarray,
            tol_m: float) -> Projection:
    """The posed model in one view; model pixels with no observed depth count as visible (a View's
    `occlusion_m` fills the sensor's holes with the known surface where it has a scan)."""
    h, w = observed_m.shape
    depth, window, uv = caster.cast(K, invert(T_world_cam) @ T_world_obj, w, h)
    visible = np.zeros((h, w), bool)
    amodal = amodal_box(uv, w, h)
    if window is None:
        return Projection(depth, visible, amodal, None, 0, 0, unclipped_box(uv) if amodal is not None else None, (0, 0, 0, 0))
    # in the observed depth's type, as numpy would add the tolerance to the array
    px_all, px_vis, x1, y1, x2, y2 = _visible(depth, observed_m, observed_m.dtype.type(tol_m), *window, visible)
    return Projection(depth, visible, amodal, (float(x1), float(y1), float(x2), float(y2)) if px_vis else None, px_all, px_vis,
                      unclipped_box(uv) if amodal is not None else None, window)


@njit(cache=True, nogil=True, error_model="numpy")
def _visible(depth: np.ndarray, observed: np.ndarray, tol: Any, x1: int, y1: int, x2: int, y2: int,
             visible: np.ndarray) -> tuple[int, int, int, int, int, int]:
    """In the window: the model's pixels visible (hit, and where the sensor saw something, not
    behind it by more than `tol`) into `visible`; the hit and visible pixels' counts and the
    visible ones' box (labels.mask_box's)."""
    n_hit = n_vis = 0
    bx1, by1, bx2, by2 = x2, y2, x1, y1
    for r in range(y1, y2):
        for c in range(x1, x2):
            z = depth[r, c]
            if z > 0:
                n_hit += 1
                o = observed[r, c]
                if o <= 0 or z <= o + tol:
                    visible[r, c] = True
                    n_vis += 1
                    bx1, bx2, by1, by2 = min(bx1, c), max(bx2, c + 1), min(by1, r), max(by2, r + 1)
    return n_hit, n_vis, bx1, by1, bx2, by2
