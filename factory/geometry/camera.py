"""Pinhole camera model in OpenCV convention and its OpenGL (pybullet) equivalent.

OpenCV: x right, y down, z forward; pixel (u, v) has its centre at integer coordinates, so
pixel column i spans [i - 0.5, i + 0.5). OpenGL cameras look down -z with y up.

Boxes (x1, y1, x2, y2) are in COCO's coordinates (`labels.mask_box`): pixel column i covers
[i, i + 1), so a point at OpenCV coordinate u lies at u + 0.5 and x2, the right edge of a box's
last pixel, is not in it. `in_box` and `pixel_index` are that convention, for every judge.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from factory.geometry.transforms import invert

# OpenCV camera frame -> OpenGL camera frame (flip y and z).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    near: float = 0.05
    far: float = 5.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def project_points(K: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """Project Nx3 camera-frame points to Nx2 pixel coordinates (z must be > 0)."""
    z = points_cam[:, 2:3]
    return (points_cam[:, :2] / z) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])


def pixel_index(uv: np.ndarray) -> np.ndarray:
    """The (column, row) of the pixel each OpenCV pixel coordinate (Nx2) falls in: floor(u + 0.5)."""
    return np.floor(np.asarray(uv, float) + 0.5).astype(int)


def in_box(uv: np.ndarray, box: Sequence[float]) -> np.ndarray:
    """Per OpenCV pixel coordinate (Nx2): whether it lies in `box` (box coordinates, see the
    module): x1 <= u + 0.5 < x2 and y1 <= v + 0.5 < y2, i.e. exactly when the pixel it falls in
    is one of the box's pixels for a box made from a mask."""
    b = np.asarray(uv, float) + 0.5
    return (b[:, 0] >= box[0]) & (b[:, 0] < box[2]) & (b[:, 1] >= box[1]) & (b[:, 1] < box[3])


def backproject(K: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Camera-frame points (Nx3) of pixels (u, v) at depths z (the inverse of `project_points`)."""
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


def backproject_depth(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (Nx3) of every pixel with depth > 0."""
    v, u = np.nonzero(depth_m > 0)
    return backproject(K, u, v, depth_m[v, u])


def gl_projection(intr: Intrinsics) -> np.ndarray:
    """4x4 OpenGL projection matrix that reproduces K (with OpenCV's pixel-centre convention)."""
    w, h, n, f = intr.width, intr.height, intr.near, intr.far
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * intr.fx / w
    P[0, 2] = 1.0 - (2.0 * intr.cx + 1.0) / w
    P[1, 1] = 2.0 * intr.fy / h
    P[1, 2] = (2.0 * intr.cy + 1.0) / h - 1.0
    P[2, 2] = -(f + n) / (f - n)
    P[2, 3] = -2.0 * f * n / (f - n)
    P[3, 2] = -1.0
    return P


def intrinsics_from_gl(P: np.ndarray, width: int, height: int) -> Intrinsics:
    """Invert `gl_projection`: recover fx, fy, cx, cy, near and far."""
    fx = P[0, 0] * width / 2.0
    fy = P[1, 1] * height / 2.0
    cx = ((1.0 - P[0, 2]) * width - 1.0) / 2.0
    cy = ((P[1, 2] + 1.0) * height - 1.0) / 2.0
    a, b = P[2, 2], P[2, 3]
    near = b / (a - 1.0)
    far = b / (a + 1.0)
    return Intrinsics(fx, fy, cx, cy, width, height, near, far)


def gl_view(T_world_cam: np.ndarray) -> np.ndarray:
    """4x4 OpenGL view matrix (world -> GL camera) of an OpenCV camera pose."""
    return CV_TO_GL @ invert(T_world_cam)


def pose_from_gl_view(V: np.ndarray) -> np.ndarray:
    """Invert `gl_view`: T_world_cam (OpenCV) from a GL view matrix."""
    return invert(CV_TO_GL @ V)


def to_gl_list(M: np.ndarray) -> list[float]:
    """Column-major flat list, the layout pybullet expects for view/projection matrices."""
    return [float(x) for x in M.T.reshape(-1)]


def from_gl_list(values: list[float] | tuple[float, ...]) -> np.ndarray:
    return np.asarray(values, dtype=float).reshape(4, 4).T


def linearize_depth(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric depth (m) from OpenGL's non-linear [0, 1] depth buffer; 0 where nothing was hit."""
    buffer = np.asarray(buffer, dtype=np.float64)
    depth = far * near / (far - (far - near) * buffer)
    depth[buffer >= 1.0] = 0.0
    return depth


def validate_intrinsics(intr: Intrinsics) -> list[tuple[str, object, str]]:
    """Problems with intrinsics as (field, value, what would be right); empty when valid."""
    problems: list[tuple[str, object, str]] = []
    for name in ("fx", "fy"):
        value = getattr(intr, name)
        if not np.isfinite(value) or value <= 0:
            problems.append((name, value, "must be a positive focal length in pixels"))
    if intr.width <= 0 or intr.height <= 0:
        problems.append(("width/height", (intr.width, intr.height), "must be positive"))
    if not (0 <= intr.cx <= intr.width):
        problems.append(("cx", intr.cx, f"must lie within the image width [0, {intr.width}]"))
    if not (0 <= intr.cy <= intr.height):
        problems.append(("cy", intr.cy, f"must lie within the image height [0, {intr.height}]"))
    if not (0 < intr.near < intr.far):
        problems.append(("near/far", (intr.near, intr.far), "need 0 < near < far"))
    return problems
