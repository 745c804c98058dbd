"""What a settled scene is and what a rendered view of it yields: plain values that simulation,
rendering, the store and the register workers share."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factory.geometry.labels import ObjectViewLabel
from factory.geometry.sampling import Light


@dataclass(frozen=True)
class PlacedObject:
    instance_id: int
    asset: str
    class_name: str
    class_id: int
    T_world_obj: np.ndarray


@dataclass(frozen=True)
class SettledScene:
    scene_index: int
    objects: tuple[PlacedObject, ...]
    dropped: tuple[tuple[str, str], ...]  # (asset, reason)
    settle_steps: int
    settled: bool
    T_world_surface: np.ndarray
    initial: tuple[np.ndarray, ...] = field(default=(), compare=False)


@dataclass(frozen=True)
class ViewRender:
    view_index: int
    rgb: np.ndarray  # HxWx3 uint8
    depth_mm: np.ndarray  # HxW uint16, 0 = no depth
    mask: np.ndarray  # HxW uint16 instance ids, 0 = background or surface
    labels: tuple[ObjectViewLabel, ...]
    light: Light
    T_world_cam: np.ndarray
    renderer: str
    # the renderer's segmentation (pybullet body per pixel, -1 = nothing) and the body of each
    # object of the scene in order: for checks of the labels, not part of the output
    seg: np.ndarray | None = field(default=None, compare=False, repr=False)
    bodies: tuple[int, ...] = field(default=(), compare=False, repr=False)
