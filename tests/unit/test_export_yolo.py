"""`factory export yolo` of a tiny synthetic run, read by a YOLO-format reader written from
Ultralytics' dataset docs (format_readers.read_yolo): the boxes are the run's visible boxes to
within a pixel; Ultralytics' own loader, where `make setup` installed it, reads the same."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from format_readers import largest_part, read_yolo, yolo_box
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
            np.testing.assert_allclose(yolo_box(cx, cy, bw, bh, w, h), o.visible_box, atol=1.0)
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


LOADER = """
import json, sys
from ultralytics.data.dataset import YOLODataset
from ultralytics.data.utils import check_det_dataset
d = check_det_dataset(sys.argv[1])
ds = YOLODataset(img_path=d["train"], data=d, augment=False, imgsz=640, rect=False, task="detect")
print(json.dumps({"names": {int(k): v for k, v in d["names"].items()}, "labels": [
    {"im_file": lab["im_file"], "shape": list(lab["shape"]), "cls": lab["cls"].ravel().tolist(), "bboxes": lab["bboxes"].tolist(),
     "normalized": lab["normalized"], "bbox_format": lab["bbox_format"]} for lab in ds.labels]}))
"""


def test_ultralytics_own_loader_reads_the_export(run, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Ultralytics' check_det_dataset and YOLODataset (no training), from `make setup`'s
    .ultralytics folder, run with this interpreter's torch in a process of their own."""
    from conftest import ROOT

    ultra = ROOT / ".ultralytics"
    if not (ultra / "ultralytics").is_dir():
        pytest.skip(f"{ultra}: no Ultralytics (make setup installs it)")
    assert main(["export", "yolo", str(run), str(tmp_path / "yolo")]) == 0
    env = {**os.environ, "PYTHONPATH": str(ultra), "YOLO_OFFLINE": "1", "YOLO_CONFIG_DIR": str(tmp_path / "cfg")}
    res = subprocess.run([sys.executable, "-c", LOADER, str(tmp_path / "yolo" / "data.yaml")], env=env, capture_output=True,
                         text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    r = open_run(run)
    assert [out["names"][str(i)] for i in range(len(out["names"]))] == r.class_names
    labels = {Path(lab["im_file"]).stem: lab for lab in out["labels"]}
    assert len(labels) == len(r)
    n = 0
    for view in r:
        lab = labels[f"scene{view.scene:06d}_view{view.view:02d}"]
        assert lab["normalized"] and lab["bbox_format"] == "xywh"
        h, w = lab["shape"]
        objs = _visible(view)
        assert len(lab["cls"]) == len(objs)
        for o, cls, (cx, cy, bw, bh) in zip(objs, lab["cls"], lab["bboxes"], strict=True):
            assert out["names"][str(int(cls))] == o.class_name
            np.testing.assert_allclose(yolo_box(cx, cy, bw, bh, w, h), o.visible_box, atol=1.0)
            n += 1
    assert n >= 4
