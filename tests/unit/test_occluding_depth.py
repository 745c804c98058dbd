"""The known empty surface hides a posed model where the sensor returned no depth (a shelf bin's
lip in front of a dark object): occluding_depth fills the sensor's holes with the scan drawn into
the view, and a label projected against it leaves out the part behind the scan."""

from __future__ import annotations

import numpy as np
import trimesh

from factory.backends.register.cloud import occluding_depth, scan_spacing
from factory.backends.register.methods import model_from_mesh
from factory.backends.register.projection import Caster, project
from factory.geometry.transforms import make_transform

W, H = 160, 120
K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
CAM = np.eye(4)  # looking along +z


def lip(z: float = 0.6, spacing: float = 0.006) -> np.ndarray:
    """A scanned strip across the lower part of the image, 0.6 m from the camera (a bin's front
    lip), as points `spacing` apart: sparser than the pixels there (1.5 px)."""
    xs, ys = np.meshgrid(np.arange(-0.4, 0.4, spacing), np.arange(0.05, 0.3, spacing))
    return np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)])


def test_the_scan_fills_only_the_sensors_holes_and_closes_between_its_points() -> None:
    depth = np.full((H, W), 1.0, np.float32)
    depth[:, :40] = 0.0  # no return at the left, above and below the lip
    scan = lip()
    out = occluding_depth(depth, K, CAM, scan, scan_spacing(scan))
    lip_rows = slice(int(60 + 150 * 0.05 / 0.6) + 1, H)  # v = 60 + fy * y / z, from y = 0.05 down
    np.testing.assert_array_equal(out[:, 40:], depth[:, 40:])  # the sensor's depth stays
    assert np.all(out[lip_rows, :40] == np.float32(0.6))  # its holes behind the lip are the lip, with no gap
    assert np.all(out[:60, :40] == 0.0)  # above the lip nothing is known
    assert abs(scan_spacing(scan) - 0.006) < 1e-6


def test_a_model_behind_the_lip_where_the_sensor_saw_nothing_is_hidden_there() -> None:
    caster = Caster(model_from_mesh(trimesh.creation.box((0.3, 0.3, 0.02)), "pack"))
    T = make_transform(np.eye(3), np.array([-0.15, 0.0, 1.0]))  # straddling the lip's top edge, left of centre
    depth = np.zeros((H, W), np.float32)  # a dark pack: the sensor saw nothing of it
    scan = lip()
    bare = project(caster, K, CAM, T, depth, 0.02)
    hidden = project(caster, K, CAM, T, occluding_depth(depth, K, CAM, scan, scan_spacing(scan)), 0.02)
    assert bare.px_all == hidden.px_all and bare.amodal_box == hidden.amodal_box  # the same model, the same silhouette
    assert bare.px_visible == bare.px_all  # without the scan all of it reads visible
    assert 0 < hidden.px_visible < bare.px_visible
    assert bare.visible_box is not None and hidden.visible_box is not None
    edge = 60 + 150 * 0.05 / 0.6
    assert bare.visible_box[3] > edge + 10 and hidden.visible_box[3] <= np.ceil(edge) + 1  # its box ends at the lip
