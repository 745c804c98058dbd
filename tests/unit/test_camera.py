import numpy as np
import pybullet as pb
from numpy.testing import assert_allclose

from factory.geometry.camera import (
    Intrinsics,
    from_gl_list,
    gl_projection,
    gl_view,
    intrinsics_from_gl,
    pose_from_gl_view,
    project_points,
    to_gl_list,
)
from factory.geometry.transforms import invert, look_at, transform_points


def test_projection_round_trips_to_K():
    intr = Intrinsics(572.4114, 573.57043, 325.2611, 242.04899, 640, 480, 0.1, 3.0)
    back = intrinsics_from_gl(from_gl_list(to_gl_list(gl_projection(intr))), 640, 480)
    assert_allclose([back.fx, back.fy, back.cx, back.cy, back.near, back.far],
                    [intr.fx, intr.fy, intr.cx, intr.cy, intr.near, intr.far], rtol=1e-9)


def test_view_round_trips_and_matches_pybullet():
    eye, target = np.array([0.4, -0.3, 0.5]), np.array([0.0, 0.05, 0.0])
    T = look_at(eye, target)
    assert_allclose(pose_from_gl_view(from_gl_list(to_gl_list(gl_view(T)))), T, atol=1e-12)
    V_pb = from_gl_list(pb.computeViewMatrix(eye.tolist(), target.tolist(), [0, 0, 1]))
    assert_allclose(gl_view(T), V_pb, atol=1e-6)


def test_look_at_is_opencv_convention():
    T = look_at(np.array([1.0, 0.0, 1.0]), np.zeros(3))
    assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) > 0
    assert T[2, 1] < 0  # image y (down) points downwards in the world
    # the target projects to the principal point
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    uv = project_points(K, transform_points(invert(T), np.zeros((1, 3))))
    assert_allclose(uv[0], [320, 240], atol=1e-9)


def test_gl_clip_coordinates_match_opencv_pixels():
    intr = Intrinsics(600.0, 610.0, 300.0, 250.0, 640, 480, 0.05, 4.0)
    T = look_at(np.array([0.3, 0.2, 0.6]), np.zeros(3))
    pts = np.random.default_rng(0).uniform(-0.1, 0.1, (20, 3))
    pc = transform_points(invert(T), pts)
    uv = project_points(intr.K, pc)
    clip = (gl_projection(intr) @ gl_view(T) @ np.c_[pts, np.ones(20)].T).T
    ndc = clip[:, :3] / clip[:, 3:4]
    col = (ndc[:, 0] + 1) / 2 * 640 - 0.5
    row = (1 - ndc[:, 1]) / 2 * 480 - 0.5
    assert_allclose(np.c_[col, row], uv, atol=1e-9)
