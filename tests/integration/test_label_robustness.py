"""Pose-estimation labels from boxes as loose as a detector's, on the real APC shelf scene: the
ground-truth visible boxes loosened to a chosen IoU with the truth (seeded), some missing, a false
box per view on the unmodelled book. No level may give a wrong label; near-truth levels label
(almost) every visible (object, view) pair. tests/bench/bench_label_robustness.py draws the curve."""

from __future__ import annotations

from pathlib import Path

import pytest

from factory.experiments.robustness import APC_MODELLED, apc_capture, label_level

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def capture(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    return apc_capture(shared_data, tmp_path_factory.mktemp("robust"))


@pytest.mark.parametrize(("iou", "drop", "false_book", "least_right"), [
    # (seed 0; the benchmark's three seeds give 67-100% right at every level, never a wrong label)
    (0.9, 0.0, False, 0.9),
    (0.6, 0.0, True, 0.9),  # the book's box, named as a modelled class and scored above the true box
    # a fifth of the boxes missing: the poses still project into every view; the tissue box's
    # best pose here sees depth violation 0.29 > 0.25 at seed 0 and is refused (two of three objects)
    (0.6, 0.2, False, 0.6),
    (0.5, 0.0, False, 0.6),
])
def test_loose_boxes_label_right_or_not_at_all(capture, iou: float, drop: float, false_book: bool, least_right: float) -> None:  # type: ignore[no-untyped-def]
    s = label_level(capture, iou, 0, drop=drop, false_book=false_book)
    assert s["pairs"] == 45 and s["right"] + s["wrong"] + s["missed"] == 45
    assert s["wrong"] == 0, s  # counts any label of the unmodelled book too
    assert s["right"] >= least_right * s["pairs"], s
    assert set(s["accepted"]) | set(s["rejected"]) == set(APC_MODELLED)
