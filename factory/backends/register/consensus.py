"""Detector boxes that agree across the views of a capture.

A detector's best box of a class in one view can sit on another object (an unmodelled book
read as the chenille stems); the capture's other views do not show that mistake at the same
place in the world. Each candidate box gives a world point (its front surface, back-projected
from the depth inside its central third); a candidate's support is its score plus, in every
other view, the best score of a box of the class that contains the point's projection and whose
own point lies within an object diameter. The best-supported candidate names the object; in each
view the box kept is the best-scoring one that agrees with it, and a view with none keeps no box.
"""

from __future__ import annotations

import numpy as np

from factory.backends.register.estimate import View
from factory.geometry.camera import backproject, in_box, project_points
from factory.geometry.registration import Box
from factory.geometry.transforms import invert

Candidates = dict[str, dict[int, list[tuple[float, Box]]]]  # class -> view -> (score, box), best first


def box_point(view: View, box: Box, depth_range_m: float) -> np.ndarray | None:
    """World point of a box's front surface: the median back-projection of the valid depth in its
    central third that lies within depth_range_m behind the nearest tenth; None without depth."""
    x1, y1, x2, y2 = box
    w, h = x2 - x1, y2 - y1
    u0, u1 = max(0, int(np.floor(x1 + w / 3))), min(view.width, int(np.ceil(x2 - w / 3)))
    v0, v1 = max(0, int(np.floor(y1 + h / 3))), min(view.height, int(np.ceil(y2 - h / 3)))
    if u1 <= u0 or v1 <= v0:
        return None
    d = view.depth_m[v0:v1, u0:u1]
    vs, us = np.nonzero(d > 0)
    if len(vs) < 5:
        return None
    z = d[vs, us]
    near = np.percentile(z, 10)
    keep = z <= near + depth_range_m
    z, us, vs = z[keep], us[keep] + u0, vs[keep] + v0
    pc = backproject(view.K, us, vs, z)
    p = np.median(pc, axis=0)
    return view.T_world_cam[:3, :3] @ p + view.T_world_cam[:3, 3]


def _inside(view: View, T_cam_world: np.ndarray, X: np.ndarray, box: Box) -> bool:
    """Whether world point X, in front of the camera, projects into `box` (`camera.in_box`)."""
    pc = T_cam_world[:3, :3] @ X + T_cam_world[:3, 3]
    if pc[2] <= 0:
        return False
    return bool(in_box(project_points(view.K, pc[None, :]), box)[0])


def consistent_boxes(cands: Candidates, views: dict[int, View], diameters: dict[str, float]) -> dict[str, dict[int, list[Box]]]:
    """Per class, the boxes that agree with the best-supported candidate (see the module)."""
    inv = {i: invert(v.T_world_cam) for i, v in views.items()}
    out: dict[str, dict[int, list[Box]]] = {}
    for cls in sorted(cands):
        diam = diameters.get(cls, 0.1)
        per_view = {i: [(s, b, box_point(views[i], b, diam)) for s, b in bs] for i, bs in sorted(cands[cls].items()) if i in views}


        def agreeing(X: np.ndarray, j: int, per_view: dict = per_view, diam: float = diam) -> list[tuple[float, Box]]:
            return [(s, b) for s, b, Y in per_view[j]
                    if _inside(views[j], inv[j], X, b) and (Y is None or float(np.linalg.norm(Y - X)) <= diam)]

        best: tuple[float, float, int, int] | None = None
        best_X = None
        for i, hyps in per_view.items():
            for k, (s, _b, X) in enumerate(hyps):
                if X is None:
                    continue
                support = s + sum(max((a for a, _ in agreeing(X, j)), default=0.0) for j in per_view if j != i)
                key = (support, s, -i, -k)
                if best is None or key > best:
                    best, best_X = key, X
        if best_X is None:  # no candidate has depth: the best box per view, as the detector ranks them
            out[cls] = {i: [bs[0][1]] for i, bs in per_view.items() if bs}
            continue
        kept = {}
        for j in per_view:
            agree = agreeing(best_X, j)
            if agree:
                kept[j] = [max(agree, key=lambda sb: sb[0])[1]]
        out[cls] = kept
    return out
