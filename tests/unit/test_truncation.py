"""Truncation by the image border, recorded apart from occlusion: a square tile (a box 2 mm
thick, facing the camera: its silhouette is the square) half out of frame keeps its amodal box
unclipped (BOP's bbox_obj), counts its silhouette's pixels outside the image (`px_count_full`)
and its `truncation`, while `visib_fract` stays the occlusion-only figure."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from factory.geometry.labels import label_object, outside_px, project_mesh, rasterize
from factory.geometry.transforms import make_transform
from factory.store.messages import label_to_proto

W, H = 160, 120
F = 100.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
SIDE, THICK = 0.2, 0.002  # a 20 cm tile, its front face 0.9 m from the camera
Z_FRONT = 0.9
HALF_PX = F * (SIDE / 2) / Z_FRONT  # the front face's half side in pixels: the silhouette, to 0.1 px
CUBE = trimesh.creation.box(extents=(SIDE, SIDE, THICK))
BODY, OCCLUDER = 7, 3


def cube_at(u_box: float, v_box: float = H / 2) -> np.ndarray:
    """T_cam_obj (= T_world_obj, the camera at the world origin) of the tile whose front face's
    centre projects to box coordinates (u_box, v_box)."""
    x = (u_box - 0.5 - K[0, 2]) * Z_FRONT / F
    y = (v_box - 0.5 - K[1, 2]) * Z_FRONT / F
    return make_transform(np.eye(3), np.array([x, y, Z_FRONT + THICK / 2]))


def perfect_seg(T: np.ndarray) -> np.ndarray:
    """The segmentation a perfect renderer gives of the cube alone: its silhouette inside the image."""
    _, faces, uv = project_mesh(CUBE.vertices, CUBE.faces, T, K, 0.05)
    seg = np.full((H, W), -1, np.int64)
    seg[rasterize(uv, faces, W, H)] = BODY
    return seg


def label(T: np.ndarray, seg: np.ndarray):  # type: ignore[no-untyped-def]
    return label_object(instance_id=1, class_name="cube", class_id=1, vertices=CUBE.vertices, faces=CUBE.faces,
                        T_world_obj=T, T_world_cam=np.eye(4), K=K, width=W, height=H, near=0.05, seg=seg, body=BODY,
                        min_visible_fraction=0.1, min_visible_px=10)


def test_a_cube_half_out_of_frame_records_its_truncation() -> None:
    T = cube_at(W)  # centred on the right border
    lab = label(T, perfect_seg(T))
    area = (2 * HALF_PX) ** 2
    assert lab.in_view and lab.visib_fract == 1.0  # nothing occludes it: occlusion alone says fully visible
    assert lab.amodal_box is not None and lab.amodal_box[2] == W  # the clipped box, as every consumer uses it
    assert lab.amodal_box_unclipped is not None
    np.testing.assert_allclose(lab.amodal_box_unclipped, (W - HALF_PX, H / 2 - HALF_PX, W + HALF_PX, H / 2 + HALF_PX), atol=0.25)
    assert lab.amodal_box_unclipped[:2] == lab.amodal_box[:2] and lab.amodal_box[3] == lab.amodal_box_unclipped[3]
    # inside, half the square; in all, the square (the raster takes in the pixels its outline
    # touches: about a pixel more along each edge)
    assert lab.px_count_all == pytest.approx(area / 2, rel=0.2)
    assert lab.px_count_full == pytest.approx(area, rel=0.2)
    assert lab.truncation == pytest.approx(0.5, abs=0.03)
    assert lab.truncation == pytest.approx((lab.px_count_full - lab.px_count_all) / lab.px_count_full)
    assert lab.visib_fract_full == pytest.approx(lab.px_count_visib / lab.px_count_full)
    assert lab.visib_fract_full == pytest.approx(0.5, abs=0.03)


def test_a_cube_inside_the_image_is_not_truncated() -> None:
    T = cube_at(W / 2)
    lab = label(T, perfect_seg(T))
    assert lab.truncation == 0.0 and lab.px_count_full == lab.px_count_all == lab.px_count_visib
    assert lab.amodal_box_unclipped == lab.amodal_box and lab.visib_fract == lab.visib_fract_full == 1.0


@pytest.mark.parametrize("u_box", [W + 0.3 * HALF_PX, -0.6 * HALF_PX], ids=["right", "left"])
def test_the_outside_share_follows_the_position(u_box: float) -> None:
    """Centre 0.3 half-sides past the right border: 65% outside; 0.6 past the left: 80%."""
    T = cube_at(u_box)
    lab = label(T, perfect_seg(T))
    inside_px = (W - (u_box - HALF_PX)) if u_box > W / 2 else (u_box + HALF_PX)
    assert lab.truncation == pytest.approx(1 - inside_px / (2 * HALF_PX), abs=0.05)


def test_occlusion_and_truncation_are_counted_apart() -> None:
    T = cube_at(W)
    seg = perfect_seg(T)
    free = label(T, seg)
    rows = np.flatnonzero((seg == BODY).any(axis=1))
    seg[rows[0]:rows[0] + len(rows) // 2][seg[rows[0]:rows[0] + len(rows) // 2] == BODY] = OCCLUDER  # the top half hidden
    hidden = label(T, seg)
    # occlusion, of the part inside the image: half of it, counted where the silhouette is more
    # than OCCLUSION_ERODE_PX inside its edges (so a little under half)
    assert 0.5 <= hidden.visib_fract <= 0.65
    assert hidden.truncation == free.truncation  # the border cuts the same share of the silhouette
    assert hidden.px_count_visib == pytest.approx(free.px_count_visib / 2, abs=HALF_PX)
    assert hidden.visib_fract_full == pytest.approx(hidden.px_count_visib / hidden.px_count_full)
    assert 0.22 <= hidden.visib_fract_full <= 0.3


def test_a_cube_wholly_outside_is_all_truncation() -> None:
    T = cube_at(W + 3 * HALF_PX)
    lab = label(T, np.full((H, W), -1, np.int64))
    assert not lab.in_view and lab.amodal_box is None and lab.truncation == 1.0
    assert lab.amodal_box_unclipped is not None and lab.amodal_box_unclipped[0] > W
    assert lab.px_count_full == pytest.approx((2 * HALF_PX) ** 2, rel=0.2) and lab.visib_fract_full == 0.0


def test_a_huge_silhouette_is_counted_coarser_to_about_the_same_pixels() -> None:
    """Bounds over the pixel budget are rasterised in steps of 2 and 4 pixels: a 2 m tile (222 px
    a side, half out) counts within 5% of its pixels outside."""
    big = trimesh.creation.box(extents=(2.0, 2.0, THICK))
    T = cube_at(W)
    front, faces, uv = project_mesh(big.vertices, big.faces, T, K, 0.05)
    half = F * 1.0 / Z_FRONT  # the square spans x W +- half, y H/2 +- half: inside, half x H of it
    exact = outside_px(uv, faces, front, W, H)
    assert exact == pytest.approx((2 * half) ** 2 - half * H, rel=0.02)
    for budget in (20_000, 5_000):
        coarse = outside_px(uv, faces, front, W, H, max_px=budget)
        assert coarse == pytest.approx(exact, rel=0.05), budget


def test_the_fields_reach_the_stored_label() -> None:
    T = cube_at(W)
    lab = label(T, perfect_seg(T))
    msg = label_to_proto(lab)
    assert msg.HasField("amodal_box_unclipped")
    b = msg.amodal_box_unclipped
    np.testing.assert_allclose((b.x1, b.y1, b.x2, b.y2), lab.amodal_box_unclipped)
    assert (msg.px_count_full, msg.truncation, msg.visib_fract_full) == (lab.px_count_full, lab.truncation, lab.visib_fract_full)
    assert msg.visib_fract == lab.visib_fract == 1.0 and msg.amodal_box.x2 == W
