"""The views' key of the registration search (ViewAgreement), a compiled loop over surface
samples: equal to the whole-array arithmetic it replaced, written here from its definition, and
right on a scene whose answer is known."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factory.backends.register.estimate import View, ViewAgreement
from factory.geometry.registration import RegisterParams
from factory.geometry.transforms import invert, look_at

W, H = 160, 120
K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])


def reference(judge: ViewAgreement, T_world_obj: np.ndarray) -> tuple[float, float, float]:
    """Surface agreement, depth violation and box IoU by whole-array numpy."""
    T = judge.T_cw @ T_world_obj
    Rt = T[:, :3, :3].transpose(0, 2, 1)
    p = judge.points[None] @ Rt + T[:, None, :3, 3]
    n = judge.normals[None] @ Rt
    z = p[..., 2]
    cos = -(p * n).sum(axis=2) / np.sqrt(np.maximum(1e-18, (p * p).sum(axis=2)))
    ok = (z > 1e-3) & (cos > 0)
    zs = np.where(ok, z, 1.0)
    wt = np.where(ok, cos / np.maximum(1e-6, zs) ** 2, 0.0)
    uf = judge.K[:, None, 0, 0] * p[..., 0] / zs + judge.K[:, None, 0, 2]
    vf = judge.K[:, None, 1, 1] * p[..., 1] / zs + judge.K[:, None, 1, 2]
    V, h, w = judge.depth.shape
    u, v = np.floor(uf).astype(np.int64), np.floor(vf).astype(np.int64)
    inside = ok & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    obs = np.where(inside, judge.depth[np.arange(V)[:, None], np.clip(v, 0, h - 1), np.clip(u, 0, w - 1)], 0.0)
    valid = obs > 0
    both, viol = wt[valid].sum(), wt[valid & (obs - z > judge.visible_tol)].sum()
    vis = valid & (z <= obs + judge.visible_tol)
    seen, agree = wt[vis].sum(), wt[vis & (np.abs(obs - z) < judge.surface_tol)].sum()
    ious = []
    for k in np.flatnonzero(judge.has_box):
        sh = vis[k] | (inside[k] & ~valid[k])
        b = judge.boxes[k]
        if sh.sum() < 3:
            ious.append(0.0)
            continue
        x1, x2, y1, y2 = uf[k][sh].min(), uf[k][sh].max(), vf[k][sh].min(), vf[k][sh].max()
        inter = max(0.0, min(x2, b[2]) - max(x1, b[0])) * max(0.0, min(y2, b[3]) - max(y1, b[1]))
        union = (x2 - x1) * (y2 - y1) + (b[2] - b[0]) * (b[3] - b[1]) - inter
        ious.append(inter / union if union > 0 else 0.0)
    return (agree / seen if seen else 0.0), (viol / both if both else 1.0), (float(np.mean(ious)) if ious else 0.0)


def patch_scene() -> tuple[SimpleNamespace, dict[int, View], dict[int, list]]:
    """A 10 cm square patch facing +z at the origin, two cameras looking at it from 1 m, their
    depth the patch (1 m) in front of a wall (2 m); no depth in one corner of each view."""
    g = np.linspace(-0.05, 0.05, 40)
    xs, ys = np.meshgrid(g, g)
    model = SimpleNamespace(points=np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1),
                            normals=np.tile([0.0, 0.0, 1.0], (xs.size, 1)))
    views, boxes = {}, {}
    for i, eye in enumerate(([0.0, 0.0, 1.0], [0.02, -0.01, 1.0])):
        T_wc = look_at(np.array(eye), np.zeros(3), np.array([0.0, 1.0, 0.0]))
        d = np.full((H, W), 2.0, np.float32)
        c = invert(T_wc) @ np.array([*model.points[[0, -1]].T, np.ones(2)])  # the patch's corners in the camera
        u = K[0, 0] * c[0] / c[2] + K[0, 2]
        v = K[1, 1] * c[1] / c[2] + K[1, 2]
        box = (float(u.min()), float(v.min()), float(u.max()), float(v.max()))
        d[int(np.floor(box[1])):int(np.floor(box[3])) + 1, int(np.floor(box[0])):int(np.floor(box[2])) + 1] = 1.0  # every pixel a sample falls in
        d[:10, :10] = 0.0
        views[i] = View(i, K, T_wc, d, W, H)
        boxes[i] = [box]
    return model, views, boxes


def test_the_compiled_key_equals_the_whole_array_arithmetic():
    model, views, boxes = patch_scene()
    judge = ViewAgreement(model, views, {0: boxes[0]}, RegisterParams())  # one view with a box, one without
    rng = np.random.default_rng(3)
    checked = 0
    for k in range(300):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
        T[:3, 3] = rng.normal(0, 0.02, 3) + [0, 0, rng.uniform(-0.05, 0.3)]
        got, want = judge(T), reference(judge, T)
        assert got == pytest.approx(want, abs=1e-12), (k, got, want)
        checked += want[0] > 0
    assert checked > 30  # poses that the views see, not only misses


def test_the_key_reads_the_scene():
    model, views, boxes = patch_scene()
    judge = ViewAgreement(model, views, boxes, RegisterParams())
    surface, violation, iou = judge(np.eye(4))  # where it is: on the observed surface, inside its boxes
    assert surface > 0.99 and violation < 0.01 and iou > 0.9
    front = np.eye(4)
    front[2, 3] = 0.05  # 5 cm toward the cameras: the sensors saw through where it would be
    surface, violation, _ = judge(front)
    assert surface < 0.01 and violation > 0.99
    behind = np.eye(4)
    behind[2, 3] = -0.05  # behind the observed patch: hidden, so neither seen nor seen through
    surface, violation, _ = judge(behind)
    assert violation < 0.01 and surface == 0.0
    assert judge.key(np.eye(4)) > judge.key(front) + 1.5
