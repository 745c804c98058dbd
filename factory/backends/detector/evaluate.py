"""A detector evaluated on a run: the paper's success rate (IoU > 0.5, right class), COCO AP
per class, and a PNG of the detections (hit, miss, false positive)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import torch

from factory.backends.detector.data import RunSource, Sample, to_samples, view_key
from factory.backends.detector.engine import predict
from factory.metrics import Detection, GroundTruth, coco_ap, match, per_image_hits, success_rate


def evaluate(model: torch.nn.Module, classes: list[str], source: RunSource, *, score_threshold: float = 0.5,
             min_visib_fract: float = 0.1, out_dir: Path | None = None, sample_images: int = 8, tta: str = "none") -> dict[str, Any]:
    """The paper's success rate and COCO AP on a run; a JSON report and a PNG of detections."""
    eval_classes = source.class_names()
    common = [c for c in eval_classes if c in classes]
    samples = to_samples(source, common, min_visib_fract=min_visib_fract)
    t0 = time.perf_counter()
    preds = predict(model, [s.image for s in samples], tta=tta)
    infer_s = time.perf_counter() - t0
    gts, dets, sizes = [], [], {}
    for i, (s, p) in enumerate(zip(samples, preds)):
        sizes[i] = (s.image.shape[1], s.image.shape[0])
        gts += [GroundTruth(i, int(c), tuple(map(float, b))) for b, c in zip(s.boxes, s.labels)]
        for b, lab, sc in zip(p["boxes"], p["labels"], p["scores"]):
            name = classes[int(lab) - 1]
            if name in common:
                dets.append(Detection(i, common.index(name) + 1, tuple(map(float, b)), float(sc)))
    succ = success_rate(gts, dets, score_threshold=score_threshold)
    ap = coco_ap(gts, dets, list(range(1, len(common) + 1)), sizes)
    per_image = per_image_hits(gts, dets, score_threshold=score_threshold)
    report = {
        "run": source.name, "images": len(samples), "objects": len(gts), "score_threshold": score_threshold, "tta": tta,
        "success_rate": succ["success_rate"], "AP": ap["AP"], "AP50": ap["AP50"],
        "hits": succ["hits"], "false_positives": succ["false_positives"],
        "ms_per_image": round(1000 * infer_s / max(1, len(samples)), 1), "device": str(next(model.parameters()).device),
        "per_image": {view_key(s.key[1], s.key[2]): list(per_image.get(i, (0, 0))) for i, s in enumerate(samples)},
        "per_class": {c: {"success_rate": succ["per_class"].get(k + 1, 0.0), **ap["per_class"].get(k + 1, {})}
                      for k, c in enumerate(common)},
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "report.json").write_text(json.dumps(report, indent=2))
        _detections_png(samples, gts, dets, common, score_threshold, out_dir / "detections.png", sample_images)
        report["files"] = [str(out_dir / "report.json"), str(out_dir / "detections.png")]
    return report


def _detections_png(samples: list[Sample], gts: list[GroundTruth], dets: list[Detection], classes: list[str],
                    thr: float, path: Path, n: int) -> None:
    from factory.sheet import DrawBox, contact_sheet, draw_boxes, write_png

    m = match(gts, dets, score_threshold=thr)
    hits = {id(g) for g in m.hits}
    images, titles = [], []
    for i, s in enumerate(samples[:n]):
        boxes = [DrawBox(g.box, classes[g.class_id - 1], (40, 200, 40) if id(g) in hits else (220, 40, 40))
                 for g in gts if g.image_id == i]
        boxes += [DrawBox(d.box, f"{classes[d.class_id - 1]} {d.score:.2f}", (240, 210, 30), dashed=True)
                  for d in m.false_positives if d.image_id == i]
        images.append(draw_boxes(s.image, boxes))
        titles.append(f"{s.key[0]} scene {s.key[1]} view {s.key[2]}")
    if images:
        write_png(path, contact_sheet(images, titles, columns=4))
