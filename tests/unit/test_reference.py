"""Solved cameras for the test-distribution generator; the bootstrap over frames; real camera statistics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factory.errors import ConfigError
from factory.geometry.reference import camera_for_reference, camera_is_plausible, matches_reference, solve_rig
from factory.geometry.transforms import invert, look_at, make_transform
from factory.metrics import bootstrap_difference
from factory.scene.cameras import bop_camera_samples


def _pose(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    return make_transform(Rotation.random(random_state=rng).as_matrix(), t)


def test_solved_camera_sees_the_object_at_the_reference_pose():
    rng = np.random.default_rng(3)
    T_world_obj = _pose(rng, np.array([0.1, -0.05, 0.03]))
    T_cam_obj = _pose(rng, np.array([0.02, -0.01, 0.8]))
    T_wc = camera_for_reference(T_world_obj, T_cam_obj)
    np.testing.assert_allclose(invert(T_wc) @ T_world_obj, T_cam_obj, atol=1e-12)
    assert matches_reference(invert(T_wc) @ T_world_obj, [T_cam_obj])


def test_rig_uses_plausible_references_and_falls_back_otherwise():
    rng = np.random.default_rng(5)
    surface = np.eye(4)
    upright = make_transform(np.eye(3), np.array([0.0, 0.0, 0.04]))
    objects = [("duck", upright), ("mug", make_transform(np.eye(3), np.array([0.12, 0.0, 0.04])))]
    eye = np.array([0.0, -0.6, 0.6])
    good = invert(look_at(eye, np.zeros(3))) @ upright  # a camera above the table looking down at the duck
    below = invert(look_at(np.array([0.0, -0.6, -0.6]), np.zeros(3))) @ upright  # would need a camera under the table
    fallback = [look_at(np.array([0.7, 0.0, 0.7]), np.zeros(3))]
    rig = solve_rig(objects, {"duck": [below, good]}, 3, fallback, surface, rng)
    assert rig.solved == 3 and rig.matches == 1
    for T in rig.T_world_cams:
        np.testing.assert_allclose(T[:3, 3], eye, atol=1e-9)
        assert camera_is_plausible(T, surface, [o for _, o in objects])
    none = solve_rig(objects, {"duck": [below]}, 2, fallback, surface, rng)
    assert none.solved == 0 and all(np.array_equal(T, fallback[0]) for T in none.T_world_cams)
    assert not camera_is_plausible(camera_for_reference(upright, below), surface, [o for _, o in objects])


def test_bootstrap_difference_interval():
    a = {i: (3, 4) for i in range(40)}
    b = {i: (1, 4) for i in range(40)}
    d = bootstrap_difference(a, b, samples=2000)
    assert d["difference"] == pytest.approx(0.5) and d["low"] == pytest.approx(0.5) and d["high"] == pytest.approx(0.5)
    rng = np.random.default_rng(0)
    noisy_a = {i: (int(rng.integers(0, 5)), 4) for i in range(40)}
    noisy_b = {i: (int(rng.integers(0, 5)), 4) for i in range(40)}
    n = bootstrap_difference(noisy_a, noisy_b, samples=4000)
    assert n["low"] < n["difference"] < n["high"] and n["high"] - n["low"] > 0.05
    same = bootstrap_difference(noisy_a, noisy_a)
    assert same["low"] == same["high"] == 0.0


def test_camera_statistics_of_the_real_lmo_frames(shared_data, tmp_path):
    samples = bop_camera_samples(shared_data / "lmo" / "test" / "000002")
    d, e = np.array(samples).T
    assert len(samples) == 40
    assert 0.6 < d.min() and d.max() < 1.2 and 0.85 < np.median(d) < 1.05  # hand-held, about a metre away
    assert 5 < e.min() and e.max() < 90 and 25 < np.median(e) < 50
    with pytest.raises(ConfigError, match="scene_gt.json"):
        bop_camera_samples(tmp_path)
