"""The views' key of the registration search (ViewAgreement), a compiled loop over surface
samples: equal to the whole-array arithmetic it replaced, written here from its definition, and
right on a scene whose answer is known; the compiled climb of that key, equal to the pattern
search written here in numpy and scipy; and the bin's walls, which no posed object may pass
through (cloud.beyond_walls, the key's fourth term and the verdict's first check)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factory.backends.register.cloud import WALL_MARGIN_M, Environment, beyond_walls
from factory.backends.register.estimate import ObjectResult, View, ViewAgreement, _climb, _verdict
from factory.geometry.registration import RegisterParams, params_from_json
from factory.geometry.transforms import invert, look_at, make_transform, transform_points

W, H = 160, 120
K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])


def reference(judge: ViewAgreement, T_world_obj: np.ndarray) -> tuple[float, float, float, float]:
    """Surface agreement, depth violation, box IoU and the share beyond the walls by whole-array numpy."""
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
    walled = 0.0
    if judge.walls.size:
        q = transform_points(judge.T_region_world @ T_world_obj, judge.points)
        walled = float(((np.abs(q[:, 0]) > judge.walls[0]) | (q[:, 1] > judge.walls[1])).mean())
    return (agree / seen if seen else 0.0), (viol / both if both else 1.0), (float(np.mean(ious)) if ious else 0.0), walled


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


def small_bin(half_xy: tuple[float, float] = (0.04, 0.05)) -> Environment:
    """A bin around the patch (8 cm wide and 10 cm deep: the patch's corners reach through its
    walls), its floor turned a little off the world's."""
    T = make_transform(Rotation.from_rotvec([0.1, -0.05, 0.3]).as_matrix(), np.array([0.005, -0.01, -0.02]))
    return Environment(T_world_region=T, region_half_xy=half_xy, walls=True)


@pytest.mark.parametrize("env", [None, small_bin()], ids=["no walls", "walls"])
def test_the_compiled_key_equals_the_whole_array_arithmetic(env):
    model, views, boxes = patch_scene()
    judge = ViewAgreement(model, views, {0: boxes[0]}, RegisterParams(), env=env)  # one view with a box, one without
    rng = np.random.default_rng(3)
    checked = crossing = 0
    for k in range(300):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
        T[:3, 3] = rng.normal(0, 0.02, 3) + [0, 0, rng.uniform(-0.05, 0.3)]
        got, want = judge(T), reference(judge, T)
        assert got == pytest.approx(want, abs=1e-12), (k, got, want)
        if env is not None:  # the kernel's walls are cloud.beyond_walls'
            assert got[3] == pytest.approx(beyond_walls(transform_points(T, judge.points), env).mean(), abs=1e-12)
        checked += want[0] > 0
        crossing += 0 < want[3] < 1
    assert checked > 30  # poses that the views see, not only misses
    assert (crossing > 30) == (env is not None)  # poses partly through the walls, where there are walls


def test_the_key_reads_the_scene():
    model, views, boxes = patch_scene()
    judge = ViewAgreement(model, views, boxes, RegisterParams())
    surface, violation, iou, walled = judge(np.eye(4))  # where it is: on the observed surface, inside its boxes
    assert surface > 0.99 and violation < 0.01 and iou > 0.9 and walled == 0.0
    front = np.eye(4)
    front[2, 3] = 0.05  # 5 cm toward the cameras: the sensors saw through where it would be
    surface, violation, _, _ = judge(front)
    assert surface < 0.01 and violation > 0.99
    behind = np.eye(4)
    behind[2, 3] = -0.05  # behind the observed patch: hidden, so neither seen nor seen through
    surface, violation, _, _ = judge(behind)
    assert violation < 0.01 and surface == 0.0
    assert judge.key(np.eye(4)) > judge.key(front) + 1.5


def reference_climb(judge: ViewAgreement, T: np.ndarray, key: float, axes: np.ndarray, centre: np.ndarray, pivot: np.ndarray,
                    steps: tuple[tuple[float, float], ...], rounds: int) -> tuple[np.ndarray, float]:
    """_climb's pattern search move by move: per step, the 18 moves (a shift either way along
    each axis, a turn either way about each through the model's centre and through the pivot),
    the best taken while it raises the key by more than 1e-6."""
    for shift, turn in steps:
        for _ in range(rounds):
            trials = []
            for j in range(9):
                a = T[:3, :3] @ axes[:, j % 3]
                for sg in (1.0, -1.0):
                    if j < 3:
                        trials.append(make_transform(np.eye(3), sg * shift * a) @ T)
                        continue
                    R = Rotation.from_rotvec(sg * np.radians(turn) * a).as_matrix()
                    c = T[:3, :3] @ centre + T[:3, 3] if j < 6 else pivot
                    trials.append(make_transform(R, c - R @ c) @ T)
            keys = [judge.key(x) for x in trials]
            b = int(np.argmax(keys))
            if keys[b] <= key + 1e-6:
                break
            T, key = trials[b], keys[b]
    return T, key


def test_the_compiled_climb_takes_the_moves_of_the_pattern_search():
    model, views, boxes = patch_scene()
    judge = ViewAgreement(model, views, boxes, RegisterParams())
    axes, centre = np.eye(3)[:, [2, 0, 1]], model.points.mean(axis=0)
    steps = ((0.04, 20.0), (0.02, 10.0), (0.01, 5.0), (0.005, 2.5))
    rng = np.random.default_rng(5)
    for k in range(6):
        T0 = make_transform(Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix(), rng.normal(0, 0.03, 3))
        pivot = rng.normal(0, 0.02, 3)
        got_T, got_key = _climb(judge, T0, judge.key(T0), axes, centre, pivot, steps, 6)
        want_T, want_key = reference_climb(judge, T0, judge.key(T0), axes, centre, pivot, steps, 6)
        assert np.allclose(got_T, want_T, atol=1e-9) and got_key == pytest.approx(want_key, abs=1e-9), k
        assert got_key > judge.key(T0)  # it climbed


def test_the_walls_are_the_sides_and_the_back_not_the_open_front_or_the_floor():
    env = Environment(T_world_region=make_transform(np.eye(3), np.array([1.0, 2.0, 0.5])), region_half_xy=(0.15, 0.21), walls=True)
    m = WALL_MARGIN_M
    local = np.array([[0.0, 0.0, 0.05],  # inside
                      [0.15 + m / 2, 0.0, 0.05], [-0.15 - m / 2, 0.1, 0.05], [0.0, 0.21 + m / 2, 0.05],  # within the margin
                      [0.15 + 2 * m, 0.0, 0.05], [-0.15 - 2 * m, 0.0, 0.05], [0.0, 0.21 + 2 * m, 0.05],  # through a side, the back
                      [0.0, -0.21 - 0.2, 0.05],  # out of the open front
                      [0.0, 0.0, -0.1], [0.0, 0.0, 0.6]])  # below the nominal floor, above the walls
    got = beyond_walls(local + [1.0, 2.0, 0.5], env)
    assert got.tolist() == [False, False, False, False, True, True, True, False, False, False]
    assert not beyond_walls(local + [1.0, 2.0, 0.5], Environment(T_world_region=env.T_world_region, region_half_xy=(0.15, 0.21))).any()  # a table


def test_a_pose_through_the_walls_loses_its_share_of_the_key_and_is_refused():
    model, views, boxes = patch_scene()
    env = small_bin((0.06, 0.07))  # the patch fits
    plain, walled = ViewAgreement(model, views, boxes, RegisterParams()), ViewAgreement(model, views, boxes, RegisterParams(), env=env)
    assert walled.key(np.eye(4)) == pytest.approx(plain.key(np.eye(4)))  # inside: the walls cost nothing
    through = make_transform(np.eye(3), env.T_world_region[:3, :3] @ [0.1, 0.0, 0.0])  # slid 10 cm along the bin's width
    share = walled(through)[3]
    assert 0.2 < share < 0.8 and walled.key(through) == pytest.approx(plain.key(through) - share)
    res = ObjectResult("patch", 1, False, "", wall_share=share, lcp=1.0, refined=True)
    assert _verdict(res, RegisterParams()).startswith(f"beyond the bin's walls {share:.2f} > 0.05")
    assert not _verdict(res, RegisterParams(max_wall_share=1.0)).startswith("beyond")
    with pytest.raises(ValueError, match="max_wall_share: 1.5"):
        params_from_json('{"max_wall_share": 1.5}')


def test_a_pose_seen_in_one_view_is_held_to_its_own_box_agreement_and_surface_bounds():
    # one view: the projected box must meet the box used at a right detector box's IoU with its
    # truth (0.5), not the unrefined search's 0.6; many views judge the box by its inside share alone
    res = ObjectResult("obj", 1, False, "", lcp=1.0, refined=True, views_with_box=1, depth_violation=0.0, surface_agreement=0.9,
                       box_agreement=0.55, box_inside=0.9, segment_inside=1.0, segment_inside_carved=1.0)
    assert _verdict(res, RegisterParams()) == "accepted"
    assert _verdict(res, RegisterParams(min_box_agreement_one_view=0.6)) == "box agreement 0.55 < 0.6 (one view)"
    assert _verdict(res, RegisterParams(min_box_agreement=0.99)) == "accepted"  # the unrefined search's bound
    res.box_agreement = 0.45
    assert _verdict(res, RegisterParams()) == "box agreement 0.45 < 0.5 (one view)"
    res.views_with_box = 3
    assert _verdict(res, RegisterParams()) == "accepted"
    res.views_with_box, res.box_agreement, res.surface_agreement = 1, 0.9, 0.79
    assert _verdict(res, RegisterParams()) == "surface agreement 0.79 < 0.8 (one view)"
    with pytest.raises(ValueError, match="min_box_agreement_one_view: -0.1"):
        params_from_json('{"min_box_agreement_one_view": -0.1}')


def test_the_suites_warm_up_compiles_the_key_with_the_signature_the_search_calls():
    # tests/warm_cache.py compiles the kernel into numba's cache before the suite starts; a call
    # that no longer matches its signature fails there without failing the suite, and every
    # test process then compiles the kernel itself
    import warm_cache

    warm_cache.compile_kernels()
