"""One box convention for every judge of "this point lies in that box": the labels' (as COCO, pixel
column i covers [i, i + 1), x2 excluded; an OpenCV pixel coordinate u lies at u + 0.5). A point
is inside a box made from a mask (`labels.mask_box`) exactly when the pixel it falls in is in the
mask, for the multi-view box check of fused clouds (`cloud.box_consistency`) and for the
cross-view box consensus alike."""

from __future__ import annotations

import numpy as np
import pytest

from factory.backends.register.cloud import box_consistency
from factory.backends.register.consensus import _inside
from factory.backends.register.estimate import View
from factory.geometry.labels import mask_box
from factory.geometry.registration import ViewGeometry

W = H = 64
F, C = 128.0, 31.5  # powers of two: a point made for pixel coordinate u projects to exactly u
K = np.array([[F, 0, C], [0, F, C], [0, 0, 1.0]])
MASK = np.zeros((H, W), bool)
MASK[20:40, 20:40] = True
BOX = mask_box(MASK)
# on the box's edges (box coordinates 20 and 40), and a tenth of a pixel either side of them
EDGES = [19.4, 19.5, 19.6, 39.4, 39.5, 39.6]


def world_points(uv: np.ndarray) -> np.ndarray:
    """Points 1 m in front of the camera (at the world origin) that project to `uv`."""
    return np.column_stack([(uv[:, 0] - C) / F, (uv[:, 1] - C) / F, np.ones(len(uv))])


def in_mask(uv: np.ndarray) -> np.ndarray:
    """Whether the pixel a point falls in (OpenCV: pixel i spans [i - 0.5, i + 0.5)) is in the mask."""
    px = np.floor(uv + 0.5).astype(int)
    return MASK[px[:, 1], px[:, 0]]


def judged_by_box_consistency(uv: np.ndarray) -> np.ndarray:
    view = ViewGeometry(K, np.eye(4), np.ones((H, W)), (BOX,))
    inside, outside = box_consistency(world_points(uv), [view])
    assert np.all(inside + outside == 1)  # every point is seen (the depth is 1 m everywhere)
    return inside == 1


def judged_by_consensus(uv: np.ndarray) -> np.ndarray:
    view = View(0, K, np.eye(4), np.ones((H, W)), W, H)
    return np.array([_inside(view, np.eye(4), X, BOX) for X in world_points(uv)])


def test_the_mask_box_is_the_pixels_edges() -> None:
    assert BOX == (20.0, 20.0, 40.0, 40.0)


@pytest.mark.parametrize("judge", [judged_by_box_consistency, judged_by_consensus], ids=["box_consistency", "consensus"])
def test_a_point_on_or_near_a_box_edge_is_inside_when_its_pixel_is(judge) -> None:  # type: ignore[no-untyped-def]
    uv = np.array([(u, 30.0) for u in EDGES] + [(30.0, v) for v in EDGES])
    expected = np.array([False, True, True, True, False, False] * 2)
    assert np.array_equal(in_mask(uv), expected)
    assert np.array_equal(judge(uv), expected), uv[judge(uv) != expected]


def test_both_judges_agree_with_the_mask_everywhere() -> None:
    rng = np.random.default_rng(3)
    uv = np.vstack([rng.uniform(12.0, 48.0, (2000, 2)), np.array([(u, v) for u in EDGES for v in EDGES])])
    truth = in_mask(uv)
    assert truth.any() and not truth.all()
    assert np.array_equal(judged_by_box_consistency(uv), truth)
    assert np.array_equal(judged_by_consensus(uv), truth)


def test_the_shared_helpers_are_the_convention() -> None:
    from factory.geometry.camera import in_box, pixel_index

    uv = np.array([(u, v) for u in EDGES for v in EDGES])
    assert np.array_equal(pixel_index(uv), np.floor(uv + 0.5).astype(int))
    assert np.array_equal(in_box(uv, BOX), in_mask(uv))
