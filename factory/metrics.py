"""Detection metrics: the paper's success rate (fraction of ground-truth objects found with
IoU > 0.5 and the right class, at a stated score threshold) and COCO AP / AP50 (pycocotools)."""

from __future__ import annotations

import contextlib
import io
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from factory.geometry.labels import box_iou

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class GroundTruth:
    image_id: int
    class_id: int
    box: Box


@dataclass(frozen=True)
class Detection:
    image_id: int
    class_id: int
    box: Box
    score: float


@dataclass
class Matches:
    hits: list[GroundTruth] = field(default_factory=list)
    misses: list[GroundTruth] = field(default_factory=list)
    false_positives: list[Detection] = field(default_factory=list)


def match(gts: list[GroundTruth], dets: list[Detection], *, iou: float = 0.5, score_threshold: float = 0.5) -> Matches:
    """Greedy one-to-one matching per image and class, highest score first."""
    out = Matches()
    by_key: dict[tuple[int, int], list[GroundTruth]] = defaultdict(list)
    for g in gts:
        by_key[(g.image_id, g.class_id)].append(g)
    used: set[int] = set()
    for d in sorted((d for d in dets if d.score >= score_threshold), key=lambda d: -d.score):
        best, best_iou = None, iou
        for g in by_key.get((d.image_id, d.class_id), []):
            if id(g) in used:
                continue
            v = box_iou(d.box, g.box)
            if v > best_iou:
                best, best_iou = g, v
        if best is None:
            out.false_positives.append(d)
        else:
            used.add(id(best))
            out.hits.append(best)
    out.misses = [g for g in gts if id(g) not in used]
    return out


def success_rate(gts: list[GroundTruth], dets: list[Detection], *, iou: float = 0.5, score_threshold: float = 0.5) -> dict[str, Any]:
    m = match(gts, dets, iou=iou, score_threshold=score_threshold)
    per_class: dict[int, list[int]] = defaultdict(lambda: [0, 0])
    for g in m.hits:
        per_class[g.class_id][0] += 1
    for g in gts:
        per_class[g.class_id][1] += 1
    return {
        "success_rate": len(m.hits) / len(gts) if gts else 0.0,
        "hits": len(m.hits), "objects": len(gts), "false_positives": len(m.false_positives),
        "per_class": {c: hit / n for c, (hit, n) in sorted(per_class.items())},
        "iou": iou, "score_threshold": score_threshold,
    }


def coco_ap(gts: list[GroundTruth], dets: list[Detection], class_ids: list[int], image_sizes: dict[int, tuple[int, int]]) -> dict[str, Any]:
    """COCO AP (IoU .50:.95) and AP50, overall and per class, with pycocotools."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    gt = COCO()
    gt.dataset = {
        "images": [{"id": i, "width": w, "height": h} for i, (w, h) in sorted(image_sizes.items())],
        "categories": [{"id": c, "name": str(c)} for c in class_ids],
        "annotations": [{"id": k + 1, "image_id": g.image_id, "category_id": g.class_id, "iscrowd": 0,
                         "bbox": [g.box[0], g.box[1], g.box[2] - g.box[0], g.box[3] - g.box[1]],
                         "area": (g.box[2] - g.box[0]) * (g.box[3] - g.box[1])} for k, g in enumerate(gts)],
    }
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        if not dets:
            return {"AP": 0.0, "AP50": 0.0, "per_class": {c: {"AP": 0.0, "AP50": 0.0} for c in class_ids}}
        dt = gt.loadRes([{"image_id": d.image_id, "category_id": d.class_id, "score": d.score,
                          "bbox": [d.box[0], d.box[1], d.box[2] - d.box[0], d.box[3] - d.box[1]]} for d in dets])
        ev = COCOeval(gt, dt, "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    prec = ev.eval["precision"]  # [iou, recall, class, area, maxdets]

    def ap(p: np.ndarray) -> float:
        v = p[p > -1]
        return float(v.mean()) if v.size else 0.0

    per_class = {}
    for k, c in enumerate(ev.params.catIds):
        per_class[c] = {"AP": ap(prec[:, :, k, 0, -1]), "AP50": ap(prec[0, :, k, 0, -1])}
    return {"AP": float(max(ev.stats[0], 0.0)), "AP50": float(max(ev.stats[1], 0.0)), "per_class": per_class}


def per_image_hits(gts: list[GroundTruth], dets: list[Detection], *, iou: float = 0.5,
                   score_threshold: float = 0.5) -> dict[int, tuple[int, int]]:
    """image id -> (objects found, objects) for a paired bootstrap over frames."""
    m = match(gts, dets, iou=iou, score_threshold=score_threshold)
    out: dict[int, list[int]] = defaultdict(lambda: [0, 0])
    for g in gts:
        out[g.image_id][1] += 1
    for g in m.hits:
        out[g.image_id][0] += 1
    return {k: (v[0], v[1]) for k, v in sorted(out.items())}


def bootstrap_difference(a: dict[Any, Any], b: dict[Any, Any], *, samples: int = 10_000,
                         seed: int = 0, level: float = 0.95) -> dict[str, float]:
    """Success rate of `a` minus `b` with a paired percentile bootstrap over frames (the same
    frames resampled for both): the difference and its `level` interval."""
    frames = sorted(set(a) & set(b))  # frame ids (ints, or "scene/view" keys of an evaluation report)
    if not frames:
        return {"difference": 0.0, "low": 0.0, "high": 0.0, "frames": 0}
    ha, hb = np.array([a[f][0] for f in frames], float), np.array([b[f][0] for f in frames], float)
    n = np.array([a[f][1] for f in frames], float)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(frames), (samples, len(frames)))
    tot = n[idx].sum(axis=1)
    diff = (ha[idx].sum(axis=1) - hb[idx].sum(axis=1)) / np.maximum(tot, 1)
    lo, hi = np.quantile(diff, [(1 - level) / 2, 1 - (1 - level) / 2])
    return {"difference": float((ha.sum() - hb.sum()) / max(n.sum(), 1)), "low": float(lo), "high": float(hi),
            "frames": len(frames), "level": level}
