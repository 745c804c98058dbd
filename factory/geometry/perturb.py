"""Boxes made as loose as a detector's (seeded): a ground-truth box moved and resized until its
IoU with the truth is a chosen value, boxes dropped, false boxes added; and the score of a
capture's auto labels against its ground truth (right, wrong, missed)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from factory.geometry.labels import box_iou

Box = tuple[float, float, float, float]


def loosen(box: Box, iou: float, rng: np.random.Generator, width: int, height: int) -> Box:
    """A box whose IoU with `box` is `iou` (to 0.005): a random direction of shift and of scale per
    side, its magnitude found by bisection; clipped to the image."""
    if not 0.0 < iou <= 1.0:
        raise ValueError(f"iou: {iou} must lie in (0, 1]")
    x1, y1, x2, y2 = box
    w, h = x2 - x1, y2 - y1
    direction = rng.uniform(-1.0, 1.0, 4) * np.array([w, h, w, h])
    if np.all(np.abs(direction) < 1e-9):
        direction = np.array([w, h, w, h])

    def at(t: float) -> Box:
        b = np.array(box) + t * direction
        b = np.array([min(b[0], b[2] - 2), min(b[1], b[3] - 2), max(b[2], b[0] + 2), max(b[3], b[1] + 2)])
        b = np.clip(b, 0, [width, height, width, height])
        return (float(b[0]), float(b[1]), float(b[2]), float(b[3]))

    if iou >= 1.0:
        return box
    lo, hi = 0.0, 1.0
    while box_iou(at(hi), box) > iou and hi < 64:
        hi *= 2
    for _ in range(60):
        mid = (lo + hi) / 2
        if box_iou(at(mid), box) > iou:
            lo = mid
        else:
            hi = mid
    return at(hi)


def perturb_boxes(boxes: Mapping[str, Mapping[int, list[Box]]], iou: float, seed: int, size: tuple[int, int], *,
                  drop: float = 0.0) -> dict[str, dict[int, list[Box]]]:
    """Every box loosened to `iou` with its truth; a share `drop` of the (class, view) boxes left
    out. Seeded per (class, view), so a level's boxes do not depend on the other classes."""
    out: dict[str, dict[int, list[Box]]] = {}
    for c in sorted(boxes):
        for vi in sorted(boxes[c]):
            key = [seed, int(vi), sum(map(ord, c))]
            if drop and np.random.default_rng(key + [1]).random() < drop:  # its own stream: the kept boxes do not move
                continue
            rng = np.random.default_rng(key)
            out.setdefault(c, {})[vi] = [loosen(b, iou, rng, *size) for b in boxes[c][vi]]
    return out


def score_labels(truth: Mapping[int, Mapping[str, Box]], auto: Mapping[int, Mapping[str, Box | None]],
                 min_iou: float = 0.5) -> dict[str, int]:
    """Per (object, view): right when the auto label's visible box has IoU > `min_iou` with the
    truth's, wrong when a label exists and does not (or names an object the view does not show),
    missed when the truth has a visible object the auto labels lack. `truth`/`auto`: view ->
    class -> visible box (None: labelled but no visible box)."""
    right = wrong = missed = 0
    for vi, objs in truth.items():
        lab = auto.get(vi, {})
        for c, b in objs.items():
            a = lab.get(c)
            if a is None:
                missed += 1
            elif box_iou(a, b) > min_iou:
                right += 1
            else:
                wrong += 1
    for vi, lab in auto.items():
        wrong += sum(1 for c, a in lab.items() if a is not None and c not in truth.get(vi, {}))
    return {"pairs": sum(len(o) for o in truth.values()), "right": right, "wrong": wrong, "missed": missed}


def visible_boxes(views: Iterable[object], classes: Iterable[str]) -> dict[int, dict[str, Box]]:
    """view -> class -> visible box of the pbm.ViewLabels-like objects (`.view_index`, `.labels.objects`)
    whose class is in `classes` and that show at least one pixel."""
    wanted = set(classes)
    out: dict[int, dict[str, Box]] = {}
    for v in views:
        row = out.setdefault(v.view_index, {})  # type: ignore[attr-defined]
        for o in v.labels.objects:  # type: ignore[attr-defined]
            if o.class_name in wanted and o.px_count_visib > 0:
                b = o.visible_box
                row[o.class_name] = (b.x1, b.y1, b.x2, b.y2)
    return out
