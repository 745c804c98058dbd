"""The compiled ray caster (projection.Caster) against open3d's ray casting of the same rays, and
a projection's labels against the whole-image arithmetic they replace: the same hits to a pixel
or two at triangle edges, the same depths to float32's precision, the same counts and boxes."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from factory.backends.register.methods import model_from_mesh
from factory.backends.register.projection import Caster, project
from factory.geometry.labels import mask_box
from factory.geometry.transforms import invert, make_transform

W, H = 200, 150
K = np.array([[180.0, 0, 97.3], [0, 180.0, 76.1], [0, 0, 1]])


def open3d_depth(mesh: trimesh.Trimesh, T_cam_obj: np.ndarray) -> np.ndarray:
    """Every pixel's ray (through the image point (u, v)) cast by open3d: the reference."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=-1).reshape(-1, 3)
    T_obj_cam = invert(T_cam_obj)
    rays = np.concatenate([np.broadcast_to(T_obj_cam[:3, 3], dirs.shape), dirs @ T_obj_cam[:3, :3].T], axis=1)
    t = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    t[~np.isfinite(t)] = 0.0
    return t.reshape(H, W)


MESHES = {"box": trimesh.creation.box((0.12, 0.08, 0.05)), "sphere": trimesh.creation.icosphere(3, radius=0.06),
          "cylinder": trimesh.creation.cylinder(radius=0.03, height=0.15, sections=40)}


@pytest.mark.parametrize("name", sorted(MESHES))
def test_the_caster_hits_what_open3d_hits_at_the_same_depth(name: str) -> None:
    mesh = MESHES[name]
    caster = Caster(model_from_mesh(mesh, name))
    rng = np.random.default_rng(3)
    for _ in range(4):
        T = make_transform(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(0.4, 0.8)]))
        ref, got = open3d_depth(mesh, T), caster.depth(K, T, W, H)
        assert (ref > 0).sum() > 300
        assert ((ref > 0) != (got > 0)).sum() <= 2  # edges: float32 rays against float64 ones
        both = (ref > 0) & (got > 0)
        np.testing.assert_allclose(got[both], ref[both], atol=1e-5)


def test_a_model_through_the_camera_plane_is_cast_where_it_lies_ahead() -> None:
    """Triangles with corners behind the camera are tried at every pixel of the window (the
    box of the corners ahead), not bounded by a projection they do not have."""
    mesh = trimesh.creation.box((0.4, 0.4, 0.4))
    caster = Caster(model_from_mesh(mesh, "slab"))
    T = make_transform(np.eye(3), np.array([0.3, 0.0, 0.1]))  # from 0.1 m behind the camera to 0.3 m ahead, off to its right
    got, window, _ = caster.cast(K, T, W, H)
    assert window is not None
    x1, y1, x2, y2 = window
    ref = np.zeros_like(got)
    ref[y1:y2, x1:x2] = open3d_depth(mesh, T)[y1:y2, x1:x2]
    assert ((ref > 0) != (got > 0)).sum() <= 2 and (ref > 0).sum() > 1000
    both = (ref > 0) & (got > 0)
    np.testing.assert_allclose(got[both], ref[both], atol=1e-5)


def test_a_projections_counts_and_boxes_are_the_whole_images() -> None:
    mesh = MESHES["box"]
    caster = Caster(model_from_mesh(mesh, "box"))
    T_world_obj = make_transform(Rotation.from_euler("xyz", [20, 35, 10], degrees=True).as_matrix(), np.array([0.02, -0.01, 0.6]))
    observed = np.full((H, W), 0.9, np.float32)
    observed[:, :90] = 0.55  # something in front of the box's left part
    observed[100:, :] = 0.0  # and no depth at the bottom
    pr = project(caster, K, np.eye(4), T_world_obj, observed, 0.02)
    depth = caster.depth(K, T_world_obj, W, H)
    hit = depth > 0
    visible = hit & ((observed <= 0) | (depth <= observed + 0.02))
    np.testing.assert_array_equal(pr.depth_m, depth)
    np.testing.assert_array_equal(pr.visible, visible)
    assert (pr.px_all, pr.px_visible) == (int(hit.sum()), int(visible.sum()))
    assert 0 < pr.px_visible < pr.px_all
    assert pr.visible_box == mask_box(visible)
    rows, cols = pr.slices()
    assert hit[rows, cols].sum() == hit.sum()  # the window holds every hit
