"""Resting surfaces as sets of boxes in the surface frame (origin at the centre of the top
of the floor, z up; a shelf bin opens towards -y)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SURFACE_KINDS = ("table", "shelf_bin", "tote")


@dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]


@dataclass(frozen=True)
class SurfaceSpec:
    kind: str
    size: tuple[float, float, float]  # table: x, y, thickness; bin/tote: inner width, depth, height
    wall_m: float = 0.01
    lip_m: float = 0.03
    T_world_surface: tuple[float, ...] = tuple(np.eye(4).reshape(-1))
    color: tuple[float, float, float, float] = (0.55, 0.45, 0.35, 1.0)

    @property
    def T(self) -> np.ndarray:
        return np.asarray(self.T_world_surface, float).reshape(4, 4)


def surface_boxes(spec: SurfaceSpec) -> list[Box]:
    sx, sy, sz = spec.size
    t = spec.wall_m
    if spec.kind == "table":
        return [Box((0.0, 0.0, -sz / 2), (sx / 2, sy / 2, sz / 2))]
    floor = Box((0.0, 0.0, -t / 2), (sx / 2 + t, sy / 2 + t, t / 2))
    side_l = Box((-(sx + t) / 2, 0.0, sz / 2), (t / 2, sy / 2 + t, sz / 2))
    side_r = Box(((sx + t) / 2, 0.0, sz / 2), (t / 2, sy / 2 + t, sz / 2))
    back = Box((0.0, (sy + t) / 2, sz / 2), (sx / 2, t / 2, sz / 2))
    if spec.kind == "shelf_bin":
        top = Box((0.0, 0.0, sz + t / 2), (sx / 2 + t, sy / 2 + t, t / 2))
        lip = Box((0.0, -(sy + t) / 2, spec.lip_m / 2), (sx / 2, t / 2, spec.lip_m / 2))
        return [floor, side_l, side_r, back, top, lip]
    front = Box((0.0, -(sy + t) / 2, sz / 2), (sx / 2, t / 2, sz / 2))
    return [floor, side_l, side_r, back, front]


def support_region(spec: SurfaceSpec, margin_m: float = 0.0) -> tuple[tuple[float, float], tuple[float, float]]:
    """x and y ranges (surface frame) over which objects may be dropped."""
    hx, hy = spec.size[0] / 2 - margin_m, spec.size[1] / 2 - margin_m
    if hx <= 0 or hy <= 0:
        raise ValueError(f"surface {spec.kind} of size {spec.size} leaves no room with margin {margin_m} m")
    return (-hx, hx), (-hy, hy)


def inner_height(spec: SurfaceSpec) -> float:
    """Free height above the floor (inf for a table)."""
    return float("inf") if spec.kind == "table" else spec.size[2]
