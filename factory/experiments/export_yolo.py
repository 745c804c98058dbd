"""`factory export yolo RUN OUT`: a run as an Ultralytics YOLO dataset, written view by view:

    OUT/images/<split>/scene<scene:06d>_view<view:02d>.png   (.jpg where the run stored JPEG)
    OUT/labels/<split>/scene<scene:06d>_view<view:02d>.txt   one line per visible object
    OUT/data.yaml                                            path, train, val, names

A label line is `class cx cy w h`: the class's 0-based index in `names` (the run's class order)
and the visible box (the instance mask's bounds), normalised by the image's width and height.
With `segments`, a line is `class x1 y1 x2 y2 ...` instead: the largest outer contour of the
object's visible mask through its border pixels' centres (the visible box's corners where the
run has no instance masks, or the mask is a line), normalised.
Ultralytics wants a `val` split: data.yaml names the same images for it (export a second run
for validation and edit `val`)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from factory.experiments.export import Progress, fresh_out, image_suffix, iter_views, refuse_non_empty, run_scenes
from schemas import physim_pb2 as pbm


def box_line(cls: int, b: pbm.Box2D, width: int, height: int) -> str:
    """`class cx cy w h` of a box in pixel corners (x1, y1, x2, y2), normalised."""
    return (f"{cls} {(b.x1 + b.x2) / 2 / width:.6f} {(b.y1 + b.y2) / 2 / height:.6f} "
            f"{(b.x2 - b.x1) / width:.6f} {(b.y2 - b.y1) / height:.6f}")


def largest_contour(visible: np.ndarray) -> np.ndarray | None:
    """The largest outer contour of a mask through its border pixels' centres, (N, 2) in box
    coordinates (pixel i covers [i, i + 1): its centre is i + 0.5), so within half a pixel of
    the mask's box; None where it has fewer than 3 points (a line or a dot)."""
    contours, _ = cv2.findContours(visible.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    c = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(float)
    return c + 0.5 if len(c) >= 3 else None


def segment_line(cls: int, polygon: np.ndarray, width: int, height: int) -> str:
    pts = np.clip(polygon / np.array([width, height], float), 0.0, 1.0)
    return f"{cls} " + " ".join(f"{x:.6f} {y:.6f}" for x, y in pts)


def _corners(b: pbm.Box2D) -> np.ndarray:
    return np.array([[b.x1, b.y1], [b.x2, b.y1], [b.x2, b.y2], [b.x1, b.y2]], float)


def view_lines(lab: pbm.ViewLabels, mask: np.ndarray, names: list[str], segments: bool) -> list[str]:
    """The label lines of one view; a class not in `names` is added to it."""
    lines = []
    for o in lab.objects:
        if o.px_count_visib == 0 or o.visible_box.x2 <= o.visible_box.x1:
            continue
        if o.class_name not in names:
            names.append(o.class_name)
        cls = names.index(o.class_name)
        if not segments:
            lines.append(box_line(cls, o.visible_box, lab.width, lab.height))
            continue
        inst = mask == o.instance_id
        poly = largest_contour(inst) if inst.any() else None
        lines.append(segment_line(cls, poly if poly is not None else _corners(o.visible_box), lab.width, lab.height))
    return lines


def data_yaml(out: Path, split: str, names: list[str]) -> str:
    """Ultralytics' dataset file (JSON strings are YAML strings)."""
    rows = "\n".join(f"  {i}: {json.dumps(n)}" for i, n in enumerate(names))
    return (f"# physim factory export (factory export yolo)\npath: {json.dumps(str(out.resolve()))}\n"
            f"train: images/{split}\nval: images/{split}  # the same images: point it at another export to validate\n"
            f"nc: {len(names)}\nnames:\n{rows}\n")


def export_yolo(run: Path, out: Path, *, split: str = "train", segments: bool = False,
                progress: Progress | None = None) -> dict[str, Any]:
    """The run as a YOLO dataset in `out` (a new or empty folder), one scene in memory at a time."""
    t0 = time.perf_counter()
    refuse_non_empty(out)  # before the run is read
    scenes, total, names = run_scenes(run)
    done = n_obj = 0
    with fresh_out(out):
        images, labels = out / "images" / split, out / "labels" / split
        images.mkdir(parents=True)
        labels.mkdir(parents=True)
        for scene, views in iter_views(run, scenes):
            for view, v in views:
                stem = f"scene{scene:06d}_view{view:02d}"
                (images / f"{stem}{image_suffix(v.rgb_png)}").write_bytes(v.rgb_png)
                lab = v.labels
                mask = np.frombuffer(v.mask, "<u2").reshape(lab.height, lab.width)
                lines = view_lines(lab, mask, names, segments)
                (labels / f"{stem}.txt").write_text("".join(line + "\n" for line in lines))
                n_obj += len(lines)
            done += len(views)
            if progress is not None:
                progress(done, total)
        (out / "data.yaml").write_text(data_yaml(out, split, names))
    seconds = time.perf_counter() - t0
    return {"format": "yolo", "out": str(out), "split": split, "scenes": len(scenes), "views": done, "objects": n_obj,
            "classes": names, "segments": segments, "data_yaml": str(out / "data.yaml"), "seconds": seconds,
            "views_per_s": done / seconds if seconds > 0 else 0.0}
