"""Detector boxes that agree across the views of a capture.

A detector's best box of a class in one view can sit on another object (an unmodelled book
read as the chenille stems); the capture's other views do not show that mistake at the same
place in the world. Each candidate box gives a world point (its front surface, back-projected
from the depth inside its central third); a candidate's support is its score plus, in every
other view, the best score of a box of the class that contains the point's projection and whose
own point lies within an object diameter. The best-supported candidate names the object; in each
view the box kept is the best-scoring one that agrees with it, and a view with none keeps no box.

A class the configuration holds more than once (`instance_caps`) may show more than one
instance: the boxes that named the first are set aside and the best-supported of the rest names
the next, while the configuration allows another and two views agree on it at a place no earlier
instance holds; each view then keeps the agreeing box whose own point is nearest. Instances after
the first are keyed `class#2`, `class#3`, ... (`instance_key`, `class_of`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from factory.backends.register.estimate import View
from factory.geometry.camera import backproject, in_box, project_points
from factory.geometry.registration import Box
from factory.geometry.transforms import invert

Candidates = dict[str, dict[int, list[tuple[float, Box]]]]  # class -> view -> (score, box), best first
INSTANCE_SEP = "#"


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


def instance_key(cls: str, k: int) -> str:
    """The boxes' key of a class's k-th instance (0-based): the class itself for the first."""
    return cls if k == 0 else f"{cls}{INSTANCE_SEP}{k + 1}"


def class_of(key: str) -> str:
    """The class of an instance key (`instance_key`)."""
    return key.split(INSTANCE_SEP, 1)[0]


def instance_of(key: str) -> int:
    """The 1-based instance number of an instance key."""
    return int(key.split(INSTANCE_SEP, 1)[1]) if INSTANCE_SEP in key else 1


def instance_caps(cfg: Any) -> dict[str, int]:
    """How many instances of each class one scene of a configuration may hold: its objects of that
    class, or, where a scene may hold more objects than there are models (drawn with
    replacement, backends.physics.settle.choose_objects), the scene's most objects."""
    per: dict[str, int] = {}
    for o in cfg.objects:
        per[o.class_name] = per.get(o.class_name, 0) + 1
    if cfg.scene.objects_max > len(cfg.objects):
        return {c: int(cfg.scene.objects_max) for c in per}
    return per


def consistent_boxes(cands: Candidates, views: dict[int, View], diameters: dict[str, float],
                     caps: dict[str, int] | None = None) -> dict[str, dict[int, list[Box]]]:
    """Per instance key, the boxes that agree with its best-supported candidate (see the module);
    `caps`: the instances a class may have (one where not named)."""
    inv = {i: invert(v.T_world_cam) for i, v in views.items()}
    out: dict[str, dict[int, list[Box]]] = {}
    for cls in sorted(cands):
        diam = diameters.get(cls, 0.1)
        per_view = {i: [(s, b, box_point(views[i], b, diam)) for s, b in bs] for i, bs in sorted(cands[cls].items()) if i in views}
        cap = (caps or {}).get(cls, 1)
        if cap <= 1:
            out[cls] = _one_instance(per_view, views, inv, diam)
            continue
        claimed: set[tuple[int, int]] = set()
        places: list[np.ndarray] = []
        for n in range(cap):
            got = _next_instance(per_view, views, inv, diam, claimed, places, need_views=1 if n == 0 else 2)
            if got is None:
                break
            out[instance_key(cls, n)] = got
    return out


def _agreeing(views: dict[int, View], inv: dict[int, np.ndarray], per_view: dict, X: np.ndarray, j: int,
              diam: float) -> list[tuple[int, float, Box, np.ndarray | None]]:
    """View j's candidates whose box holds X's projection and whose own point lies within `diam` of X."""
    return [(k, s, b, Y) for k, (s, b, Y) in enumerate(per_view[j])
            if _inside(views[j], inv[j], X, b) and (Y is None or float(np.linalg.norm(Y - X)) <= diam)]


def _best_supported(per_view: dict, agree: Any, skip: Any = None) -> np.ndarray | None:
    """The front-surface point of the candidate with the most support: its score plus, in every
    other view, the best score among `agree(j, X)`; candidates without depth, or that
    `skip(i, k, X)`, left out. None when none is left."""
    best: tuple[float, float, int, int] | None = None
    best_X = None
    for i, hyps in per_view.items():
        for k, (s, _b, X) in enumerate(hyps):
            if X is None or (skip is not None and skip(i, k, X)):
                continue
            support = s + sum(max((a[1] for a in agree(j, X)), default=0.0) for j in per_view if j != i)
            key = (support, s, -i, -k)
            if best is None or key > best:
                best, best_X = key, X
    return best_X


def _one_instance(per_view: dict, views: dict[int, View], inv: dict[int, np.ndarray], diam: float) -> dict[int, list[Box]]:
    def agree(j: int, X: np.ndarray) -> list[tuple[int, float, Box, np.ndarray | None]]:
        return _agreeing(views, inv, per_view, X, j, diam)

    best_X = _best_supported(per_view, agree)
    if best_X is None:  # no candidate has depth: the best box per view, as the detector ranks them
        return {i: [bs[0][1]] for i, bs in per_view.items() if bs}
    kept = {}
    for j in per_view:
        if got := agree(j, best_X):
            kept[j] = [max(got, key=lambda a: a[1])[2]]
    return kept


def _next_instance(per_view: dict, views: dict[int, View], inv: dict[int, np.ndarray], diam: float,
                   claimed: set[tuple[int, int]], places: list[np.ndarray], need_views: int) -> dict[int, list[Box]] | None:
    """The best-supported unclaimed candidate away from every earlier instance's place, with the
    box of each view that agrees with it (the nearest by its own point); its boxes claimed. None
    when no candidate is left or fewer than `need_views` views agree on the best."""
    def free(j: int, X: np.ndarray) -> list[tuple[int, float, Box, np.ndarray | None]]:
        return [a for a in _agreeing(views, inv, per_view, X, j, diam) if (j, a[0]) not in claimed]

    def taken_or_near(i: int, k: int, X: np.ndarray) -> bool:
        return (i, k) in claimed or any(float(np.linalg.norm(X - P)) < diam / 2 for P in places)

    best_X = _best_supported(per_view, free, taken_or_near)
    if best_X is None:
        return None
    kept: dict[int, list[Box]] = {}
    taken = []
    for j in per_view:
        if agree := free(j, best_X):
            k, _s, b, _Y = min(agree, key=lambda a: (float(np.linalg.norm(a[3] - best_X)) if a[3] is not None else np.inf, -a[1]))
            kept[j] = [b]
            taken.append((j, k))
    if len(kept) < need_views:
        return None
    claimed.update(taken)
    places.append(best_X)
    return kept
