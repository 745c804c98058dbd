"""The registration fits' compiled steps (methods.py): the rigid fit of matched points, of many
point triplets at once, and the moved points, each equal to the numpy arithmetic they replaced
(written here from its definition); and `settle` on a model whose pose is known."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from factory.backends.register.methods import Model, Registration, _kabsch_many, _kabsch_matched, _moved
from factory.geometry.transforms import make_transform, transform_points


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The rigid transform that maps `src` points onto `dst` (least squares): the SVD of their
    centred cross-covariance, reflections excluded."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    R = Vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
    return make_transform(R, cd - R @ cs)


def random_pose(rng: np.random.Generator, turn: float = 1.0, shift: float = 0.1) -> np.ndarray:
    return make_transform(Rotation.from_rotvec(rng.normal(0, turn, 3)).as_matrix(), rng.normal(0, shift, 3))


def test_the_moved_points_are_transform_points():
    rng = np.random.default_rng(0)
    pts, T = rng.normal(size=(500, 3)), random_pose(rng)
    assert np.allclose(_moved(T, pts), transform_points(T, pts), atol=1e-14)


def test_the_fit_of_matched_points_is_kabsch_on_those_that_have_a_match():
    rng = np.random.default_rng(1)
    dst = rng.normal(size=(400, 3))
    src = rng.normal(size=(300, 3))
    idx = rng.integers(0, 400, 300)
    idx[rng.random(300) < 0.3] = 400  # cKDTree's mark of no neighbour within its bound
    T, n = _kabsch_matched(src, dst, idx)
    ok = idx < 400
    assert n == ok.sum() and np.allclose(T, _kabsch(src[ok], dst[idx[ok]]), atol=1e-12)
    T_true = random_pose(rng)
    T, n = _kabsch_matched(src, transform_points(T_true, src), np.arange(300))  # exact matches: the pose itself
    assert n == 300 and np.allclose(T, T_true, atol=1e-12)
    T, n = _kabsch_matched(src, dst, np.full(300, 400))
    assert n == 0 and np.array_equal(T, np.eye(4))  # nothing matched: no fit


def test_the_fits_of_many_triplets_are_kabsch_each():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(50, 3, 3))
    dst = np.stack([transform_points(random_pose(rng), s) + rng.normal(0, 0.01, (3, 3)) for s in src])
    got = _kabsch_many(src, dst)
    assert got.shape == (50, 4, 4)
    for k in range(50):
        assert np.allclose(got[k], _kabsch(src[k], dst[k]), atol=1e-12), k
        assert np.allclose(got[k][:3, :3] @ got[k][:3, :3].T, np.eye(3), atol=1e-12) and np.linalg.det(got[k][:3, :3]) > 0
    assert _kabsch_many(np.zeros((0, 3, 3)), np.zeros((0, 3, 3))).shape == (0, 4, 4)


def test_settle_brings_a_near_pose_onto_the_model():
    rng = np.random.default_rng(3)
    g = rng.uniform(-0.05, 0.05, (3000, 3))
    g[:, 2] = 0.02 * np.sin(40 * g[:, 0]) + 0.01 * np.cos(30 * g[:, 1])  # a wavy sheet: the fit is defined
    model = Model("sheet", g, np.tile([0.0, 0.0, 1.0], (len(g), 1)), np.zeros((0, 3)), np.zeros((0, 3), np.int64), 0.15)
    reg = Registration(model, 0.005)
    T_true = random_pose(rng, turn=0.3, shift=0.2)  # the model in the world
    cloud = transform_points(T_true, g[::3])
    # a fraction of the samples' spacing off: each cloud point's nearest model point is its own
    T_off = make_transform(Rotation.from_rotvec([0.002, -0.001, 0.0015]).as_matrix(), np.array([0.0002, -0.0001, 0.00015]))
    start = np.linalg.inv(T_off @ T_true)  # T_model_world a little off
    got = reg.settle(cloud, start)
    assert np.allclose(got @ T_true, np.eye(4), atol=1e-9) and not np.allclose(start @ T_true, np.eye(4), atol=1e-5)
    assert np.array_equal(reg.settle(cloud, start), reg.settle(cloud.copy(), start.copy()))  # reruns agree exactly


def test_compiled_icp_is_open3ds_point_to_plane_icp():
    """The compiled ICP (methods.icp over the model's k-d tree) against open3d's
    registration_icp with the same stages, kernel and stopping rule, from a pose a little off."""
    import open3d as o3d

    from factory.backends.register.methods import COARSE, FINE, icp, to_pcd

    rng = np.random.default_rng(7)
    g = rng.uniform(-0.06, 0.06, (4000, 3))
    g[:, 2] = 0.02 * np.sin(40 * g[:, 0]) + 0.015 * np.cos(25 * g[:, 1])  # a wavy sheet: every direction constrained
    dz = np.stack([-0.8 * np.cos(40 * g[:, 0]), 0.375 * np.sin(25 * g[:, 1]), np.ones(len(g))], axis=1)
    normals = dz / np.linalg.norm(dz, axis=1, keepdims=True)
    model = Model("sheet", g, normals, np.zeros((0, 3)), np.zeros((0, 3), np.int64), 0.17)
    reg = Registration(model, 0.005)
    T_true = random_pose(rng, turn=0.5, shift=0.2)
    cloud = transform_points(T_true, g[::4]) + rng.normal(0, 0.0005, (1000, 3))
    start = np.linalg.inv(make_transform(Rotation.from_rotvec([0.03, -0.02, 0.04]).as_matrix(), np.array([0.004, -0.003, 0.002])) @ T_true)
    T = start
    ref = o3d.pipelines.registration
    for dist, k, iterations in COARSE + FINE:
        T = np.asarray(ref.registration_icp(to_pcd(cloud), to_pcd(g, normals), dist * 0.005, T,
                                            ref.TransformationEstimationPointToPlane(ref.TukeyLoss(k=k * 0.005)),
                                            ref.ICPConvergenceCriteria(max_iteration=iterations)).transformation)
    got = icp(reg.score.tree, normals, cloud, start, 0.005)
    assert np.allclose(got, T, atol=1e-9)
    err = got @ T_true  # the identity at the true pose
    assert np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))) < 1.0 and np.linalg.norm(err[:3, 3]) < 0.002
    assert np.degrees(np.arccos(np.clip((np.trace((start @ T_true)[:3, :3]) - 1) / 2, -1, 1))) > 2.0  # from 3 degrees off


def test_icp_leaves_the_directions_its_matches_do_not_constrain():
    """On a flat square the matches hold the normal's shift and the tilts; the in-plane shifts
    and the turn about the normal are free, and the compiled step does not move them."""
    from factory.backends.register.methods import icp

    rng = np.random.default_rng(8)
    g = np.column_stack([rng.uniform(-0.05, 0.05, (3000, 2)), np.zeros(3000)])
    model = Model("plate", g, np.tile([0.0, 0.0, 1.0], (3000, 1)), np.zeros((0, 3)), np.zeros((0, 3), np.int64), 0.15)
    reg = Registration(model, 0.005)
    start = make_transform(Rotation.from_rotvec([0.02, -0.01, 0.0]).as_matrix(), np.array([0.0, 0.0, 0.004]))  # tilted and lifted
    got = icp(reg.score.tree, model.normals, g[::3] * [0.8, 0.8, 1.0], start, 0.005)
    moved = transform_points(got, g[::3] * [0.8, 0.8, 1.0])
    assert np.abs(moved[:, 2]).max() < 1e-6  # back onto the plane
    # the free directions (in-plane shift, turn about z) did not move: the centre stays where the start put it
    assert np.allclose(transform_points(got, np.zeros((1, 3)))[0, :2], transform_points(start, np.zeros((1, 3)))[0, :2], atol=1e-4)
