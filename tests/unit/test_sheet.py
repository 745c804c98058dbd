"""The drawings of labels.png, checked by their pixels without a label job: dashed boxes have
gaps where solid ones have none, the legend shows each style with its words, and a capture's box
of an object without a model is grey, dashed and captioned "not modelled"."""

from __future__ import annotations

import numpy as np

from factory.pipelines.label import CAPTURE_BOX_COLOR, UNMODELLED_BOX_COLOR, label_sheet_boxes, label_sheet_legend
from factory.sheet import DASH_PX, GAP_PX, LEGEND_ROW_PX, DrawBox, LegendEntry, contact_sheet, draw_boxes, draw_legend
from schemas import physim_pb2 as pbm

RED, GREEN = (255, 0, 0), (0, 255, 0)


def _runs(line: np.ndarray) -> list[tuple[bool, int]]:
    """(drawn, length) runs along a line of booleans."""
    edges = np.flatnonzero(np.diff(line.astype(np.int8))) + 1
    bounds = [0, *edges.tolist(), len(line)]
    return [(bool(line[a]), b - a) for a, b in zip(bounds[:-1], bounds[1:])]


def test_a_dashed_box_has_gaps_and_a_solid_one_none() -> None:
    img = np.zeros((100, 200, 3), np.uint8)
    out = draw_boxes(img, [DrawBox((10, 10, 90, 90), "", RED, dashed=True), DrawBox((110, 10, 190, 90), "", GREEN)])
    solid_top = (out[10, 110:190] == GREEN).all(axis=1)
    assert solid_top.all()
    dashed_top = (out[10, 10:80] == RED).all(axis=1)  # from the corner, seven dashes and their gaps
    assert _runs(dashed_top) == [(True, DASH_PX), (False, GAP_PX)] * 7
    right = (out[10:80, 89] == RED).all(axis=1)  # drawn clockwise: the right side from the top corner
    assert _runs(right) == [(True, DASH_PX), (False, GAP_PX)] * 7
    for side in (out[10:90, 10], out[89, 10:90]):  # the other two (from the far corners) dashed too
        drawn = (side == RED).all(axis=1)
        assert 0.5 < drawn.mean() < 0.7, drawn.mean()


def test_the_legend_shows_each_style_and_its_words() -> None:
    bar = draw_legend(400, [LegendEntry("solid", GREEN), LegendEntry("dashed", RED, dashed=True)])
    assert bar.shape == (2 * LEGEND_ROW_PX + 6, 400, 3)
    y0, y1 = 3 + LEGEND_ROW_PX // 2, 3 + LEGEND_ROW_PX + LEGEND_ROW_PX // 2  # the two rows' middles
    assert (bar[y0, 8:8 + 36] == GREEN).all(axis=1).all()  # a solid sample
    assert _runs((bar[y1, 8:8 + 36] == RED).all(axis=1)) == [(True, DASH_PX), (False, GAP_PX)] * 3 + [(True, DASH_PX)]
    for row in (bar[3:3 + LEGEND_ROW_PX], bar[3 + LEGEND_ROW_PX:]):  # the words: dark pixels right of the sample
        assert (row[:, 50:].max(axis=2) < 100).sum() > 30
    sheet = contact_sheet([np.zeros((50, 80, 3), np.uint8)] * 2, ["a", "b"], legend=[LegendEntry("solid", GREEN)])
    plain = contact_sheet([np.zeros((50, 80, 3), np.uint8)] * 2, ["a", "b"])
    assert sheet.shape[0] == plain.shape[0] + LEGEND_ROW_PX + 6 and (sheet[: plain.shape[0]] == plain).all()


def _labels(*objects: tuple[str, tuple[float, float, float, float]]) -> pbm.ViewLabels:
    lab = pbm.ViewLabels()
    for k, (name, box) in enumerate(objects, start=1):
        o = lab.objects.add(instance_id=k, class_name=name, px_count_visib=100, visib_fract=0.8)
        o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2 = box
    return lab


def test_the_capture_box_of_an_unmodelled_object_is_captioned() -> None:
    real = _labels(("duck", (10, 50, 40, 78)), ("book", (50, 10, 90, 40)))
    auto = _labels(("duck", (11, 50, 41, 78)))
    boxes = label_sheet_boxes(auto, real, {"duck"})
    capture_duck, capture_book, auto_duck = boxes
    assert capture_duck.dashed and capture_duck.color == CAPTURE_BOX_COLOR and capture_duck.text == ""
    assert capture_book.dashed and capture_book.color == UNMODELLED_BOX_COLOR and capture_book.text == "book: not modelled"
    assert not auto_duck.dashed and auto_duck.text == "duck 0.80"
    img = draw_boxes(np.zeros((80, 120, 3), np.uint8), boxes)
    assert (img[10:25, 50:90] == UNMODELLED_BOX_COLOR).all(axis=2).sum() > 50  # the caption's background
    assert [e.dashed for e in label_sheet_legend(True)] == [False, True, True]
    assert "no model" in label_sheet_legend(True)[2].text and len(label_sheet_legend(False)) == 2
