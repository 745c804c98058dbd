"""Flip test-time augmentation: the mirrored pass's boxes are mapped back and fused with the
plain pass's, per class, without losing a detection either pass made alone."""

from __future__ import annotations

import numpy as np
import pytest

from factory.backends.detector.engine import fuse_flipped, predict
from factory.errors import ConfigError


def dets(boxes: list[list[float]], labels: list[int], scores: list[float]) -> dict[str, np.ndarray]:
    return {"boxes": np.array(boxes, np.float32).reshape(-1, 4), "labels": np.array(labels, np.int64),
            "scores": np.array(scores, np.float32)}


def test_a_box_found_by_both_passes_is_averaged_and_keeps_the_higher_score() -> None:
    plain = dets([[10, 10, 50, 50]], [1], [0.9])
    flipped = dets([[52, 12, 88, 52]], [1], [0.6])  # in the mirrored image of width 100: [12, 12, 48, 52]
    out = fuse_flipped(plain, flipped, 100)
    assert len(out["boxes"]) == 1 and out["scores"][0] == pytest.approx(0.9)
    np.testing.assert_allclose(out["boxes"][0], (np.array([10, 10, 50, 50]) * 0.9 + np.array([12, 12, 48, 52]) * 0.6) / 1.5, rtol=1e-6)


def test_other_classes_and_lone_boxes_are_kept_mirrored_back_in_score_order() -> None:
    plain = dets([[10, 10, 50, 50], [60, 0, 90, 30]], [1, 2], [0.7, 0.4])
    flipped = dets([[52, 12, 88, 52], [0, 60, 20, 90]], [2, 3], [0.8, 0.5])  # class 2 over class 1's box: not fused
    out = fuse_flipped(plain, flipped, 100)
    got = {(int(lab), tuple(np.round(b, 1))) for b, lab in zip(out["boxes"], out["labels"])}
    assert got == {(1, (10.0, 10.0, 50.0, 50.0)), (2, (12.0, 12.0, 48.0, 52.0)), (2, (60.0, 0.0, 90.0, 30.0)),
                   (3, (80.0, 60.0, 100.0, 90.0))}
    assert list(out["scores"]) == sorted(out["scores"], reverse=True)


def test_no_detections_and_an_unknown_mode() -> None:
    empty = dets([], [], [])
    out = fuse_flipped(empty, empty, 640)
    assert out["boxes"].shape == (0, 4) and len(out["labels"]) == len(out["scores"]) == 0
    with pytest.raises(ConfigError, match="tta"):
        predict(None, [], tta="rotate")  # type: ignore[arg-type]
