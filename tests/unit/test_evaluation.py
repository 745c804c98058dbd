import pytest

from factory.metrics import Detection, GroundTruth, coco_ap, match, success_rate

GTS = [GroundTruth(1, 1, (10, 10, 50, 50)), GroundTruth(1, 2, (100, 100, 160, 140)), GroundTruth(2, 1, (20, 30, 80, 90))]
SIZES = {1: (320, 240), 2: (320, 240)}


def _perfect():
    return [Detection(g.image_id, g.class_id, g.box, 0.9) for g in GTS]


def test_perfect_predictions():
    assert success_rate(GTS, _perfect())["success_rate"] == 1.0
    r = coco_ap(GTS, _perfect(), [1, 2], SIZES)
    assert r["AP50"] == pytest.approx(1.0) and r["AP"] == pytest.approx(1.0)


def _shift_to_iou(box, target):
    """Shift a box horizontally until its IoU with itself is `target`."""
    x1, y1, x2, y2 = box
    w = x2 - x1
    d = w * (1 - target) / (1 + target)  # IoU = (w-d)/(w+d)
    return (x1 + d, y1, x2 + d, y2)


def test_shifted_boxes_with_iou_04_count_nothing():
    dets = [Detection(g.image_id, g.class_id, _shift_to_iou(g.box, 0.4), 0.9) for g in GTS]
    assert success_rate(GTS, dets)["success_rate"] == 0.0
    assert coco_ap(GTS, dets, [1, 2], SIZES)["AP50"] == pytest.approx(0.0)


def test_wrong_class_counts_nothing():
    dets = [Detection(g.image_id, 3 - g.class_id, g.box, 0.9) for g in GTS]
    assert success_rate(GTS, dets)["success_rate"] == 0.0
    assert coco_ap(GTS, dets, [1, 2], SIZES)["AP50"] == pytest.approx(0.0)


def test_score_threshold_and_one_to_one():
    dets = [Detection(1, 1, (10, 10, 50, 50), 0.3), Detection(1, 1, (10, 10, 50, 50), 0.95), Detection(1, 1, (11, 10, 51, 50), 0.9)]
    m = match(GTS, dets, score_threshold=0.5)
    assert len(m.hits) == 1 and len(m.false_positives) == 1 and len(m.misses) == 2
    r = success_rate(GTS, dets, score_threshold=0.2)
    assert r["success_rate"] == pytest.approx(1 / 3) and r["per_class"] == {1: 0.5, 2: 0.0}
