"""Pose-estimation labels from boxes as loose as a detector's, on the real APC shelf scene: the
ground-truth visible boxes loosened to a chosen IoU with the truth (seeded), some missing, a false
box per view on the unmodelled book. Down to IoU 0.5 every visible (object, view) pair is labelled
right and the book never. tests/bench/bench_label_robustness.py draws the curve."""

from __future__ import annotations

from pathlib import Path

import pytest

from factory.experiments.robustness import APC_MODELLED, apc_capture, label_level

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def capture(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    return apc_capture(shared_data, tmp_path_factory.mktemp("robust"))


@pytest.mark.parametrize(("iou", "drop", "false_book"), [  # IoU 0.9: the chenille test below
    # a fifth of the boxes missing (the poses still project into every view) and a false box on
    # the book, named as a modelled class and scored above the true box, in one labelling
    (0.6, 0.2, True),
    (0.5, 0.0, False),
])
def test_loose_boxes_label_almost_every_pair_and_never_the_book(capture, iou: float, drop: float, false_book: bool) -> None:  # type: ignore[no-untyped-def]
    s = label_level(capture, iou, 0, drop=drop, false_book=false_book)
    assert s["pairs"] == 45 and s["right"] + s["wrong"] + s["missed"] == 45
    # the benchmark's three seeds label every pair right at every level (docs/results/labelling.md)
    assert s["right"] >= 0.9 * s["pairs"], s
    assert s["wrong"] == 0, s  # counts any label of the unmodelled book too
    assert set(s["accepted"]) | set(s["rejected"]) == set(APC_MODELLED)


def test_the_bins_scan_hides_what_the_sensor_missed_behind_its_lip(capture) -> None:  # type: ignore[no-untyped-def]
    # at IoU 0.6, seed 2, the chenille pack's pose is a few centimetres off, and its lower part,
    # where the sensor returned no depth, counted visible: 3 views' labels fell to IoU 0.45-0.49
    # with the truth. The empty bin's scan drawn into each view hides that part behind the lip.
    s = label_level(capture, 0.6, 2)
    assert s["right"] == 45 and s["wrong"] == 0, s


def test_the_search_finds_the_chenille_packs_pose_from_boxes_at_iou_0_9(capture) -> None:  # type: ignore[no-untyped-def]
    # at IoU 0.9, seed 2, the four best candidates of the search missed the pack's pose (the one
    # found was turned 174 degrees, and 3 views' labels were wrong); six find it, and a candidate
    # that floats over the pack's sensor holes, on no cloud part, cannot win on the views' key
    s = label_level(capture, 0.9, 2)
    assert s["right"] == 45 and s["wrong"] == 0, s


def test_the_chenille_pack_is_not_posed_through_the_bins_wall_at_iou_0_5(capture) -> None:  # type: ignore[no-untyped-def]
    # at IoU 0.5, seed 2, the search kept the pack turned end for end, part of it through the bin's
    # side wall, where no view sees it: 3 views' labels were wrong (IoU 0.4-0.5 with the truth).
    # With the walls in the views' key the pose stays inside the bin
    s = label_level(capture, 0.5, 2)
    assert s["right"] == 45 and s["wrong"] == 0, s


def test_one_views_stray_points_do_not_refuse_the_tissue_box_at_iou_0_7(capture) -> None:  # type: ignore[no-untyped-def]
    # at IoU 0.7, seed 1, the tissue box's pose is right, but a quarter of its cloud was a 17 cm
    # run of points off its side that one view returned and six others looked through: counted,
    # only 74% of the cloud lay inside the model's extent, and the box was refused (30 of 45)
    s = label_level(capture, 0.7, 1)
    assert "kleenex_tissue_box" in s["accepted"], s["rejected"]
    assert s["right"] == 45 and s["wrong"] == 0, s
