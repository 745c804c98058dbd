"""How pose-estimation labelling holds up as boxes get as loose as a detector's, on an imported
real capture (the APC shelf scene): boxes loosened to a chosen IoU with the truth, some dropped,
false boxes on an unmodelled object; the labels scored against the capture's ground truth."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from factory.geometry.perturb import perturb_boxes, score_labels, visible_boxes
from factory.geometry.registration import Boxes, RegisterParams
from factory.scene.spec import SceneConfig

APC_MODELLED = ("creativity_chenille_stems", "kleenex_tissue_box", "laugh_out_loud_joke_book")
APC_UNMODELLED = "i_am_a_bunny_book"


@dataclass
class Capture:
    cfg: SceneConfig
    images: list[Any]  # pbm.ViewImages
    params: RegisterParams
    models: Any  # handlers.capture.Models
    background: np.ndarray | None
    truth_boxes: Boxes  # the modelled classes' ground-truth visible boxes
    book_boxes: dict[int, Any]  # view -> the unmodelled book's visible box
    size: tuple[int, int]


def apc_capture(shared_data: Path, work: Path, root: Path | None = None) -> Capture:
    """The APC shelf scene imported into `work`, with its configuration restricted to the
    modelled objects, the bin scan as background, and the ground truth's boxes."""
    from factory.experiments.importers import import_apc
    from factory.handlers.capture import Models, gt_boxes, load_background
    from factory.scene.load import load_config
    from factory.store.dataset import read_views
    from factory.store.reader import read_metadata

    root = root or Path(__file__).resolve().parents[2]
    run = work / "apc-real"
    if not run.exists():
        import_apc(shared_data / "apc" / "shelf-scene-0000", run)
    cfg = load_config(root / "examples" / "apc_shelf.toml")
    cfg = replace(cfg, objects=tuple(o for o in cfg.objects if o.class_name in APC_MODELLED))
    images = [v for _, v in sorted(read_views(run).items())]
    T_bin = tuple(json.loads(read_metadata(run)["physim.run"]["T_world_bin"]))
    params = RegisterParams(background_cloud=str(shared_data / "apc" / "bins" / "binB.ply"), background_T_world=T_bin)
    book = gt_boxes(images, [APC_UNMODELLED]).get(APC_UNMODELLED, {})
    lab = images[0].labels
    return Capture(cfg, images, params, Models(cfg, params.voxel_m), load_background(params.background_cloud, T_bin),
                   gt_boxes(images, list(APC_MODELLED)), {i: bs[0] for i, bs in book.items()}, (lab.width, lab.height))


def level_boxes(cap: Capture, iou: float, seed: int, *, drop: float = 0.0, false_book: bool = False) -> Boxes:
    """The loosened boxes; with `false_book`, each view also gets a box on the unmodelled book
    named as one of the modelled classes (seeded), scored above that class's true box, and the
    cross-view consensus (factory.backends.register.consensus) picks the boxes as for a detector."""
    boxes = perturb_boxes(cap.truth_boxes, iou, seed, cap.size, drop=drop)
    if not false_book:
        return boxes
    from factory.backends.register.consensus import consistent_boxes
    from factory.handlers.capture import to_view

    cands: dict[str, dict[int, list[tuple[float, Any]]]] = {c: {i: [(0.8, b) for b in bs] for i, bs in per.items()} for c, per in boxes.items()}
    rng = np.random.default_rng([seed, 7])
    for vi, b in sorted(cap.book_boxes.items()):
        c = APC_MODELLED[int(rng.integers(len(APC_MODELLED)))]
        cands.setdefault(c, {}).setdefault(vi, []).insert(0, (0.9, b))
    views = {v.view_index: to_view(v) for v in cap.images}
    return consistent_boxes(cands, views, {c: cap.models.reg[c].model.diameter_m for c in APC_MODELLED})


def label_level(cap: Capture, iou: float, seed: int, *, drop: float = 0.0, false_book: bool = False,
                params: RegisterParams | None = None) -> dict[str, Any]:
    """Label the capture from one level's boxes; the pairs right, wrong and missed, the poses kept."""
    from factory.handlers.capture import label_views

    boxes = level_boxes(cap, iou, seed, drop=drop, false_book=false_book)
    results, out = label_views(cap.cfg, cap.models, 0, cap.images, boxes, params or cap.params, cap.background)
    s = score_labels(visible_boxes(cap.images, APC_MODELLED), visible_boxes(out.views, APC_MODELLED + (APC_UNMODELLED,)))
    s["accepted"] = sorted(r.class_name for r in results if r.accepted)
    s["rejected"] = {r.class_name: r.reason for r in results if not r.accepted}
    return s


def plot_curve(rows: list[dict[str, Any]], path: Path) -> Path:
    """Share of pairs right and wrong against the boxes' IoU with the truth."""
    from factory.sheet import write_png

    w, h, m = 520, 340, 50
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.line(img, (m, h - m), (w - m, h - m), (0, 0, 0), 1)
    cv2.line(img, (m, m), (m, h - m), (0, 0, 0), 1)
    xs = sorted({r["iou"] for r in rows})
    lo, hi = min(xs + [0.5]), max(xs + [1.0])

    def px(x: float, y: float) -> tuple[int, int]:
        return int(m + (hi - x) / max(1e-9, hi - lo) * (w - 2 * m)), int(h - m - y * (h - 2 * m))

    for k in range(0, 11, 2):
        cv2.putText(img, f"{k / 10:.1f}", (10, px(lo, k / 10)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for x in xs:
        cv2.putText(img, f"{x:.1f}", (px(x, 0)[0] - 10, h - m + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for key, color in (("right", (40, 160, 40)), ("wrong", (220, 40, 40))):
        pts = [px(x, float(np.mean([r[key] / r["pairs"] for r in rows if r["iou"] == x]))) for x in xs]
        for a, b in zip(pts, pts[1:]):
            cv2.line(img, a, b, color, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 4, color, -1, cv2.LINE_AA)
    cv2.putText(img, "share of (object, view) pairs: right / wrong", (m, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "box IoU with the truth", (w // 2 - 70, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return write_png(path, img)
