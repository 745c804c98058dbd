"""A run source restricted to some view indices (and classes): what a cross-validated experiment
trains and evaluates on, so a held-out view never reaches a trainer given the others."""

from __future__ import annotations

import numpy as np

from factory.backends.detector.data import ViewSubset, to_samples
from factory.store.messages import encode_png
from schemas import physim_pb2 as pbm


class Source:
    name = "capture"

    def __init__(self, views: list[pbm.ViewImages]) -> None:
        self._views = views

    def class_names(self) -> list[str]:
        return ["duck", "book", "mug"]

    def views(self) -> list[pbm.ViewImages]:
        return self._views


def _view(scene: int, view: int) -> pbm.ViewImages:
    labels = pbm.ViewLabels(scene_index=scene, view_index=view, width=40, height=30, source="real")
    for i, name in enumerate(("duck", "book")):
        o = labels.objects.add(class_name=name, px_count_visib=100)
        o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2 = 2.0 + 15 * i, 2.0, 14.0 + 15 * i, 20.0
    return pbm.ViewImages(view_index=view, rgb_png=encode_png(np.zeros((30, 40, 3), np.uint8)), labels=labels)


def test_only_the_named_view_indices_of_every_scene_are_kept() -> None:
    src = Source([_view(s, v) for s in (0, 1) for v in range(4)])
    sub = ViewSubset(src, frozenset({1, 3}))
    assert sub.name == "capture" and sub.class_names() == ["duck", "book", "mug"]
    assert sub.keys() == ["0/1", "0/3", "1/1", "1/3"]
    assert [s.key for s in to_samples(sub, sub.class_names())] == [("capture", 0, 1), ("capture", 0, 3), ("capture", 1, 1), ("capture", 1, 3)]
    assert ViewSubset(src, frozenset({7})).views() == []


def test_a_class_subset_leaves_the_other_classes_unlabelled() -> None:
    sub = ViewSubset(Source([_view(0, 0)]), frozenset({0}), ("mug", "duck"))
    assert sub.class_names() == ["duck", "mug"]  # in the source's order
    (s,) = to_samples(sub, sub.class_names())
    assert s.labels.tolist() == [1] and s.boxes.tolist() == [[2.0, 2.0, 14.0, 20.0]]
