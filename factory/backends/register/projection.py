"""Accepted poses back into every view: the posed model ray-cast into the camera (open3d), its
amodal box from the silhouette, its visible mask by a z-buffer test against the observed depth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from factory.backends.register.methods import Model
from factory.geometry.camera import project_points
from factory.geometry.labels import amodal_box, mask_box, unclipped_box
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

    @property
    def visib_fract(self) -> float:
        return self.px_visible / self.px_all if self.px_all else 0.0


class Caster:
    """Ray-casts one model (model frame) from any camera pose."""

    def __init__(self, model: Model) -> None:
        self.model = model
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(model.vertices.astype(np.float32)), o3d.core.Tensor(model.faces.astype(np.uint32)))

    def depth(self, K: np.ndarray, T_cam_obj: np.ndarray, width: int, height: int) -> np.ndarray:
        """Model depth (metres along the optical axis) per pixel; 0 = background."""
        out = np.zeros((height, width), np.float32)
        v_cam = transform_points(T_cam_obj, self.model.vertices)
        front = v_cam[:, 2] > 1e-3
        if not front.any():
            return out
        box = amodal_box(project_points(K, v_cam[front]), width, height)
        if box is None:
            return out
        x1, y1, x2, y2 = int(box[0]), int(box[1]), int(np.ceil(box[2])), int(np.ceil(box[3]))
        u, v = np.meshgrid(np.arange(x1, x2), np.arange(y1, y2))
        dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=-1).reshape(-1, 3)
        T_obj_cam = invert(T_cam_obj)
        rays = np.concatenate([np.broadcast_to(T_obj_cam[:3, 3], dirs.shape), dirs @ T_obj_cam[:3, :3].T], axis=1)
        t = self.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        t[~np.isfinite(t)] = 0.0  # unit z in the camera frame: t is the depth
        out[y1:y2, x1:x2] = t.reshape(u.shape)
        return out


def project(caster: Caster, K: np.ndarray, T_world_cam: np.ndarray, T_world_obj: np.ndarray, observed_m: np.ndarray,
            tol_m: float) -> Projection:
    """The posed model in one view; model pixels with no observed depth count as visible (a View's
    `occlusion_m` fills the sensor's holes with the known surface where it has a scan)."""
    h, w = observed_m.shape
    T_cam_obj = invert(T_world_cam) @ T_world_obj
    depth = caster.depth(K, T_cam_obj, w, h)
    hit = depth > 0
    visible = hit & ((observed_m <= 0) | (depth <= observed_m + tol_m))
    v_cam = transform_points(T_cam_obj, caster.model.vertices)
    front = v_cam[:, 2] > 1e-3
    uv = project_points(K, v_cam[front]) if front.any() else np.zeros((0, 2))
    amodal = amodal_box(uv, w, h)
    return Projection(depth, visible, amodal, mask_box(visible), int(hit.sum()), int(visible.sum()),
                      unclipped_box(uv) if amodal is not None else None)
