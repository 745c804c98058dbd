"""One-to-one matching of labels of the same class: two instances each find their own label."""

from __future__ import annotations

from factory.geometry.labels import box_iou, match_boxes


def test_two_instances_each_match_their_own_label() -> None:
    a, b = (0.0, 0.0, 10.0, 10.0), (8.0, 0.0, 18.0, 10.0)  # two overlapping mugs
    truth = [("mug", a), ("mug", b), ("duck", (30.0, 30.0, 40.0, 40.0))]
    found = [("mug", (8.5, 0.0, 18.0, 10.0)), ("mug", (0.0, 0.5, 10.0, 10.0))]
    got = match_boxes(truth, found, 0.5)
    assert [(i, j) for i, j, _ in got] == [(0, 1), (1, 0)]
    assert got[0][2] == box_iou(a, found[1][1])


def test_one_label_is_not_counted_for_two_instances_nor_across_classes() -> None:
    a = (0.0, 0.0, 10.0, 10.0)
    truth = [("mug", a), ("mug", (1.0, 0.0, 11.0, 10.0))]
    assert len(match_boxes(truth, [("mug", a)], 0.5)) == 1
    assert match_boxes(truth, [("duck", a)]) == []
    assert match_boxes([("mug", a)], [("mug", (20.0, 20.0, 30.0, 30.0))], 0.5) == []
