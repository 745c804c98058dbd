"""Loosened boxes hit the IoU asked for, are seeded, and the label score counts right, wrong and missed."""

from __future__ import annotations

import numpy as np
import pytest

from factory.geometry.labels import box_iou
from factory.geometry.perturb import loosen, perturb_boxes, score_labels


@pytest.mark.parametrize("iou", [0.9, 0.8, 0.7, 0.6, 0.5])
def test_a_loosened_box_has_the_iou_asked_for(iou: float) -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        x1, y1 = rng.uniform(50, 300, 2)
        b = (x1, y1, x1 + rng.uniform(20, 150), y1 + rng.uniform(20, 150))
        out = loosen(b, iou, rng, 640, 480)
        assert abs(box_iou(out, b) - iou) < 0.005, (b, out)
        assert 0 <= out[0] < out[2] <= 640 and 0 <= out[1] < out[3] <= 480


def test_perturbation_is_seeded_per_class_and_view_and_drops_a_share() -> None:
    boxes = {c: {v: [(100.0 + v, 100.0, 180.0 + v, 170.0)] for v in range(40)} for c in ("a", "b")}
    one = perturb_boxes(boxes, 0.7, 5, (640, 480))
    assert one == perturb_boxes(boxes, 0.7, 5, (640, 480))
    assert one != perturb_boxes(boxes, 0.7, 6, (640, 480))
    assert perturb_boxes({"a": boxes["a"]}, 0.7, 5, (640, 480))["a"] == one["a"]  # independent of the other classes
    dropped = perturb_boxes(boxes, 0.7, 5, (640, 480), drop=0.2)
    kept = sum(len(v) for v in dropped.values())
    assert 40 <= kept <= 76 and all(dropped[c][v] == one[c][v] for c in dropped for v in dropped[c])
    with pytest.raises(ValueError, match="iou"):
        loosen((0, 0, 10, 10), 0.0, np.random.default_rng(0), 640, 480)


def test_labels_are_scored_right_wrong_and_missed() -> None:
    truth = {0: {"a": (0, 0, 10, 10), "b": (20, 20, 30, 30)}, 1: {"a": (0, 0, 10, 10)}}
    auto = {0: {"a": (1, 1, 10, 10), "c": (50, 50, 60, 60)}, 1: {"a": (5, 5, 15, 15)}}
    assert score_labels(truth, auto) == {"pairs": 3, "right": 1, "wrong": 2, "missed": 1}
