"""The compiled k-d tree (nearest.py) against scipy's cKDTree: the same neighbours, distances and
marks of none, with and without a bound, on clouds with ties and duplicates; and settle compiled
whole against its steps written in numpy and scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from factory.backends.register.methods import Model, Registration, _kabsch_matched
from factory.backends.register.nearest import KDTree
from factory.geometry.transforms import transform_points


@pytest.mark.parametrize("n", [1, 7, 9, 500, 6000])
def test_the_tree_answers_as_ckdtree(n: int) -> None:
    rng = np.random.default_rng(n)
    pts = rng.normal(size=(n, 3)) * [0.1, 0.05, 0.02]
    q = np.concatenate([pts[rng.integers(0, n, 300)] + rng.normal(0, 0.004, (300, 3)), rng.normal(size=(100, 3)) * 0.3])
    ref, got = cKDTree(pts), KDTree(pts)
    for bound in (0.002, 0.01, 0.05, np.inf):
        d0, i0 = ref.query(q, distance_upper_bound=bound)
        d1, i1 = got.query(q, bound)
        np.testing.assert_array_equal(i1, i0)
        np.testing.assert_array_equal(d1, d0)
    assert (np.isfinite(ref.query(q, distance_upper_bound=0.01)[0])).any()


def test_ties_and_duplicates_give_a_nearest_point_at_the_nearest_distance() -> None:
    grid = np.stack(np.meshgrid(*[np.arange(6.0)] * 3), axis=-1).reshape(-1, 3)
    pts = np.concatenate([grid, grid[:50]])  # duplicates
    q = grid[::7] + 0.5  # equidistant from eight grid points
    d0, _ = cKDTree(pts).query(q)
    d1, i1 = KDTree(pts).query(q)
    np.testing.assert_array_equal(d1, d0)
    np.testing.assert_allclose(np.linalg.norm(pts[i1] - q, axis=1), d0)
    on = KDTree(pts).query(grid[:5], 1.0)  # a point on a tree point: distance 0; the bound is strict, as cKDTree's
    assert np.all(on[0] == 0.0) and np.all(KDTree(pts).query(grid[:5] + [1.0, 0, 0], 1.0)[1] < len(pts))
    far = KDTree(pts).query(np.array([[0.0, 0.0, -1.0]]), 1.0)
    assert far[0][0] == np.inf and far[1][0] == len(pts)


def test_bad_points_are_refused() -> None:
    with pytest.raises(ValueError, match="N x 3"):
        KDTree(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="N x 3"):
        KDTree(np.zeros((5, 2)))


def test_settle_compiled_is_its_steps() -> None:
    rng = np.random.default_rng(5)
    g = rng.uniform(-0.05, 0.05, (3000, 3))
    g[:, 2] = 0.02 * np.sin(40 * g[:, 0]) + 0.01 * np.cos(30 * g[:, 1])
    model = Model("sheet", g, np.tile([0.0, 0.0, 1.0], (len(g), 1)), np.zeros((0, 3)), np.zeros((0, 3), np.int64), 0.15)
    reg = Registration(model, 0.005)
    cloud = g[::4] + rng.normal(0, 0.002, (750, 3))
    T = np.eye(4)
    T[:3, 3] = [0.003, -0.002, 0.001]
    ref = T.copy()
    tree = cKDTree(g)
    for _ in range(3):
        _, idx = tree.query(transform_points(ref, cloud), distance_upper_bound=reg.score.inlier_m)
        ref = _kabsch_matched(cloud, g, idx)[0]
    np.testing.assert_allclose(reg.settle(cloud, T), ref, atol=1e-15)
