"""Free-space carving of an object's fused cloud (registration.seen_through): a point that the
views looked through, more of them than saw it, is not the object's, and the extent check of a
pose judges the rest. One view's stray points do not count against the right model."""

from __future__ import annotations

import numpy as np

from factory.geometry.registration import ViewGeometry, extent_share, seen_through
from factory.geometry.transforms import make_transform

W, H = 200, 200
K = np.array([[200.0, 0, 100], [0, 200.0, 100], [0, 0, 1]])


def view(x: float, depth: np.ndarray) -> ViewGeometry:
    """A camera at (x, 0, 0) looking along +z, no rotation."""
    return ViewGeometry(K, make_transform(np.eye(3), np.array([x, 0.0, 0.0])), depth, ())


def wall(z: float) -> np.ndarray:
    return np.full((H, W), z, np.float32)


def test_points_the_views_looked_through_are_carved_and_seen_ones_kept() -> None:
    views = [view(x, wall(1.0)) for x in (-0.1, 0.0, 0.1)]  # three views of a wall 1 m away
    on_wall = np.array([[0.0, 0.0, 1.0], [0.05, 0.02, 1.0]])
    floating = np.array([[0.0, 0.0, 0.7]])  # in front of the wall: every view saw the wall behind it
    assert not seen_through(on_wall, views, 0.02).any()
    assert seen_through(floating, views, 0.02).all()


def test_one_view_looking_through_is_not_enough_nor_as_many_as_saw_it() -> None:
    p = np.array([[0.0, 0.0, 0.7]])
    near, far = wall(0.7), wall(1.0)
    assert not seen_through(p, [view(0.0, near), view(0.0, far)], 0.02).any()  # one through, one saw it
    assert not seen_through(p, [view(0.0, near), view(0.0, near), view(0.0, far), view(0.0, far)], 0.02).any()  # two and two
    assert seen_through(p, [view(0.0, near), view(0.0, far), view(0.0, far)], 0.02).all()  # two through, one saw it
    holes = wall(0.0)  # no depth there: no vote either way
    assert not seen_through(p, [view(0.0, holes), view(0.0, holes), view(0.0, holes)], 0.02).any()
    occluded = wall(0.5)  # something in front hides it: no vote
    assert not seen_through(p, [view(0.0, occluded)] * 3, 0.02).any()


def test_a_stray_run_of_one_views_points_no_longer_counts_outside_the_model() -> None:
    rng = np.random.default_rng(0)
    model = rng.uniform(-0.05, 0.05, (2000, 3)) + [0.0, 0.0, 1.0]  # a 10 cm cube's points, 1 m away
    face = np.column_stack([rng.uniform(-0.05, 0.05, (300, 2)), np.full(300, 0.95)])  # its front face, seen
    stray = np.column_stack([np.linspace(-0.25, -0.08, 100), np.zeros(100), np.linspace(0.8, 0.9, 100)])  # off its side
    cloud = np.concatenate([face, stray])
    depth = wall(1.5)
    u = np.arange(W)[None, :].repeat(H, 0)
    v = np.arange(H)[:, None].repeat(W, 1)
    x, y = (u + 0.5 - 100) / 200 * 0.95, (v + 0.5 - 100) / 200 * 0.95
    depth[(np.abs(x) <= 0.06) & (np.abs(y) <= 0.06)] = 0.95  # the face (and a margin), seen by every view from straight ahead
    views = [view(0.0, depth)] * 3
    carved = seen_through(cloud, views, 0.02)
    assert not carved[:300].any() and carved[300:].all()
    assert extent_share(cloud, model, np.eye(4), 0.01) < 0.8
    assert extent_share(cloud[~carved], model, np.eye(4), 0.01) == 1.0
