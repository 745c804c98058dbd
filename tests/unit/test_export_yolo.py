"""`factory export yolo` of a tiny synthetic run, read by a YOLO-format reader written from
Ultralytics' dataset docs (format_readers.read_yolo): the boxes are the run's visible boxes to
within a pixel."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from format_readers import largest_part, read_yolo
from test_export_bop import make_synthetic_run

from factory.cli import main
from factory.store import open_run


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, renderer: Any) -> Path:
    return make_synthetic_run(tmp_path_factory.mktemp("export-yolo") / "run", renderer)


def _visible(view) -> list[Any]:  # type: ignore[no-untyped-def]
    return [o for o in view.objects if o.px_count_visib > 0]


def test_boxes_are_the_runs_visible_boxes(run, tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    capsys.readouterr()
    assert main(["export", "yolo", str(run), str(tmp_path / "yolo")]) == 0
    res = json.loads(capsys.readouterr().out)
    data, images = read_yolo(tmp_path / "yolo")
    r = open_run(run)
    names = data["names"]
    assert [names[i] for i in range(len(names))] == r.class_names and data["val"] == data["train"]
    assert res["views"] == len(r) == len(images) and res["seconds"] > 0
    n = 0
    for view in r:
        img, rows = images[f"scene{view.scene:06d}_view{view.view:02d}"]
        np.testing.assert_array_equal(img[..., ::-1], view.image)
        h, w = img.shape[:2]
        objs = _visible(view)
        assert len(rows) == len(objs)
        for o, (cls, cx, cy, bw, bh) in zip(objs, rows, strict=True):
            assert names[int(cls)] == o.class_name
            box = ((cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h)
            np.testing.assert_allclose(box, o.visible_box, atol=1.0)
            n += 1
    assert n == res["objects"] and n >= 4


def test_segments_are_polygons_of_the_visible_masks(run, tmp_path) -> None:  # type: ignore[no-untyped-def]
    assert main(["export", "yolo", str(run), str(tmp_path / "seg"), "--segments"]) == 0
    data, images = read_yolo(tmp_path / "seg")
    n = 0
    for view in open_run(run):
        img, rows = images[f"scene{view.scene:06d}_view{view.view:02d}"]
        h, w = img.shape[:2]
        for o, row in zip(_visible(view), rows, strict=True):
            poly = np.asarray(row[1:]).reshape(-1, 2) * (w, h)
            assert data["names"][int(row[0])] == o.class_name and len(poly) >= 3
            part, box = largest_part(view.mask == o.instance_id)
            if part.sum() < 3:
                continue  # a dot: its box's corners
            np.testing.assert_allclose((*poly.min(axis=0), *poly.max(axis=0)), box, atol=1.0)
            drawn = np.zeros((h, w), np.uint8)
            cv2.fillPoly(drawn, [np.round(poly - 0.5).astype(np.int32)], 1)
            assert (drawn.astype(bool) & part).sum() >= 0.95 * part.sum()
            n += 1
    assert n >= 4


def test_a_non_empty_out_is_refused(run, tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "taken"
    (out / "images").mkdir(parents=True)
    capsys.readouterr()
    assert main(["export", "yolo", str(run), str(out)]) == 2
    assert str(out) in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["images"] and not any((out / "images").iterdir())
