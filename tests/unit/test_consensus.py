"""Detector boxes kept by agreement across views (factory.backends.register.consensus), on depth images
of two flat patches seen by three cameras."""

from __future__ import annotations

import numpy as np

from factory.backends.register.consensus import box_point, consistent_boxes
from factory.backends.register.estimate import View

W, H, F = 320, 240, 300.0
K = np.array([[F, 0, 159.5], [0, F, 119.5], [0, 0, 1.0]])
PATCHES = {"A": 0.0, "B": 0.3}  # world x of two 10 cm squares at z = 1 m (the wall at 2 m)


def camera(x: float) -> View:
    T = np.eye(4)
    T[0, 3] = x
    depth = np.full((H, W), 2.0, np.float32)
    for px in PATCHES.values():
        x1, y1, x2, y2 = patch_box(x, px)
        depth[int(y1):int(y2), int(x1):int(x2)] = 1.0
    return View(0, K, T, depth, W, H)


def patch_box(cam_x: float, patch_x: float) -> tuple[float, float, float, float]:
    u = lambda X: F * (X - cam_x) / 1.0 + 159.5 + 0.5  # noqa: E731  (box coordinates)
    v = lambda Y: F * Y / 1.0 + 119.5 + 0.5  # noqa: E731
    return (u(patch_x - 0.05), v(-0.05), u(patch_x + 0.05), v(0.05))


def test_box_point_is_the_front_surface_in_the_world():
    view = camera(0.1)
    p = box_point(view, patch_box(0.1, 0.3), 0.1)
    assert p is not None and np.allclose(p, [0.3, 0.0, 1.0], atol=0.01)
    assert box_point(view, (0, 0, 2, 2), 0.1) is None  # central third of a 2 px box: no pixel


def test_the_box_that_agrees_across_views_wins_over_a_higher_score():
    views = {i: camera(x) for i, x in enumerate((0.0, 0.1, -0.1))}
    a = {i: patch_box(x, PATCHES["A"]) for i, x in enumerate((0.0, 0.1, -0.1))}
    b = {i: patch_box(x, PATCHES["B"]) for i, x in enumerate((0.0, 0.1, -0.1))}
    # view 0: the wrong object scores higher; view 1: only the right one; view 2: only the wrong one
    cands = {"duck": {0: [(0.9, b[0]), (0.6, a[0])], 1: [(0.8, a[1])], 2: [(0.7, b[2])]}}
    # B is supported by views 0 and 2 (0.9 + 0.7), A by views 0 and 1 (0.6 + 0.8): add a third view of A
    views[3] = camera(0.05)
    cands["duck"][3] = [(0.75, patch_box(0.05, PATCHES["A"]))]
    out = consistent_boxes(cands, views, {"duck": 0.15})
    assert out["duck"] == {0: [a[0]], 1: [a[1]], 3: [patch_box(0.05, PATCHES["A"])]}  # view 2 keeps no box
    # without agreement to weigh (a single view), the best score stays
    assert consistent_boxes({"duck": {0: cands["duck"][0]}}, views, {"duck": 0.15}) == {"duck": {0: [b[0]]}}


def test_boxes_without_depth_fall_back_to_the_best_score():
    views = {0: camera(0.0)}
    views[0].depth_m[:] = 0.0
    cands = {"duck": {0: [(0.9, (10.0, 10.0, 60.0, 60.0)), (0.5, (100.0, 100.0, 150.0, 150.0))]}}
    assert consistent_boxes(cands, views, {"duck": 0.1}) == {"duck": {0: [(10.0, 10.0, 60.0, 60.0)]}}
