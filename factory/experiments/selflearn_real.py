"""Self-learning on one real (or any imported multi-view) capture, cross-validated over its views.

A synthetic-only detector (the `physics` generator at a Table I budget, a factory run, trained
once) does not depend on the fold. The capture's views are split into F folds: the views with
`view_index % F == k` are held out in fold k. Per fold, the other views are labelled by pose
estimation from the synthetic detector's boxes (a factory run of the label pipeline, restricted
to those views), and two detectors are retrained from the synthetic one's weights: on synthetic
+ those auto labels, and, as the upper bound, on synthetic + the capture's ground-truth boxes of
the same views. All three are evaluated on the fold's held-out views; the report gives each
fold and all views pooled, with paired bootstrap intervals over views.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from factory.errors import ConfigError
from factory.experiments.table1 import Budget, Generate
from factory.metrics import bootstrap_difference
from factory.pipelines.generate import make_pipeline
from factory.pipelines.label import LabelPipeline, LabelSpec, label_config, label_report
from factory.scene.spec import SceneConfig

DETECTORS = ("synthetic", "auto", "gt")
TITLES = {"synthetic": "synthetic only", "auto": "+ auto labels", "gt": "+ ground-truth labels"}
DIFFERENCES = (("auto", "synthetic"), ("gt", "synthetic"))

# Labels some of a capture's views: (label configuration, label pipeline, runs folder) -> the run's summary.
Label = Callable[[SceneConfig, LabelPipeline, Path], dict[str, Any]]


@dataclass(frozen=True)
class Fold:
    index: int
    held_out: tuple[int, ...]  # view indices evaluated on
    labelled: tuple[int, ...]  # view indices labelled and trained on


def split_folds(view_indices: list[int], folds: int) -> list[Fold]:
    """Fold k holds out the views with view_index % folds == k and labels the rest."""
    views = sorted(set(view_indices))
    return [Fold(k, tuple(v for v in views if v % folds == k), tuple(v for v in views if v % folds != k)) for k in range(folds)]


def check_capture(cfg: SceneConfig, capture: Path, folds: int) -> list[Fold]:
    """The folds of a capture, or a ConfigError naming what is wrong: too few or too many folds
    (each must hold out a view and label another), a run without views or without depth, a
    configuration with classes the capture does not show."""
    from factory.store.dataset import read_index, read_views

    if folds < 2:
        raise ConfigError("<args>", "--folds", f"{folds}: at least 2 (fold k holds out the views with view_index % folds == k)")
    if not any(capture.glob("shard-*.mcap")):
        raise ConfigError(str(capture), "--real", "not a run folder (no shard-*.mcap)")
    stored = [(int(s), v) for s, vs in read_index(capture)["scenes"].items() for v in vs]
    indices = sorted({v for _, v in stored})
    if not indices:
        raise ConfigError(str(capture), "--real", "holds no views")
    split = split_folds(indices, folds)
    empty = [f.index for f in split if not f.held_out]
    if empty:
        raise ConfigError("<args>", "--folds", f"{folds} folds of the view indices {indices}: fold(s) {empty} would hold out no "
                                               f"view (view_index % {folds}); at most {len(indices)} folds")
    views = read_views(capture)  # only the views with an image
    flat = [f"{s}/{v}" for s, v in sorted(stored) if (s, v) not in views or not np.frombuffer(views[s, v].depth_mm, "<u2").any()]
    if flat:
        raise ConfigError(str(capture), "--real", f"views without an image or depth ({', '.join(flat[:5])}"
                                                  f"{', ...' if len(flat) > 5 else ''}): pose estimation needs RGB-D")
    have = _class_names(capture, views.values())
    missing = [c for c in cfg.class_names if c not in have]
    if missing:
        raise ConfigError(cfg.source, "objects", f"classes {missing} are not in the capture {capture.name} (it shows {have}): "
                                                 "the configuration's classes must be the capture's")
    return split


def _class_names(capture: Path, views: Iterable[Any]) -> list[str]:
    """The capture's classes as its metadata names them, else as its labels do (as LocalRun's,
    without importing the detector's torch for a check)."""
    from factory.store.reader import read_metadata

    meta = read_metadata(capture).get("physim.run", {})
    if "class_names" in meta:
        return list(json.loads(meta["class_names"]))
    return sorted({o.class_name for v in views for o in v.labels.objects})


def run_selflearn_real(cfg: SceneConfig, capture: Path, out: Path, budget: Budget, generate: Generate, label: Label, *,
                       folds: int = 3, retrain_steps: int | None = None, real_share: float = 0.5, params: dict[str, Any] | None = None,
                       score_threshold: float = 0.5, arch: str | None = None, pretrained: str = "imagenet",
                       tta: str = "none", progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The experiment; writes selflearn_real.md / .json / .png in `out` (after every fold) and
    returns the report. `retrain_steps`: the retrained detectors' steps from the synthetic one's
    weights (default half the budget's). `real_share`: about this share of the retraining
    samples are the capture's labelled views (repeated; 0: each once, as many as the synthetic
    images drown them: a fold labels ten views against hundreds of synthetic images)."""
    from factory.backends.detector.config import DEFAULT_ARCH

    split = check_capture(cfg, capture, folds)  # before torch is imported: a refusal is quick
    arch = arch or DEFAULT_ARCH
    retrain_steps = retrain_steps or max(1, budget.steps // 2)
    if not 0.0 <= real_share < 1.0:
        raise ConfigError("<args>", "--real-share", f"{real_share}: must lie in [0, 1)")
    gcfg, gpipe = make_pipeline(replace(cfg, num_scenes=budget.scenes), "physics")
    synthetic_model = out / "model-synthetic"
    lcfgs = [label_config(cfg, capture, f"fold{f.index}") for f in split]
    pipes = [LabelPipeline(lc, LabelSpec(capture, "model", synthetic_model, params, views=f.labelled)) for lc, f in zip(lcfgs, split)]
    out.mkdir(parents=True, exist_ok=True)  # every input checked, every pipeline made: nothing is refused past here
    from factory.backends.detector.data import LocalRun

    t0 = time.time()
    note = progress or (lambda msg: None)
    fit = _Trainer(budget, arch, pretrained, cfg.seed, note)
    timing: dict[str, Any] = {}
    note(f"generating: physics, {gcfg.num_scenes} scenes")
    t = time.time()
    data_run = generate(gcfg, gpipe, out / "data")
    timing["generate_s"] = round(time.time() - t, 1)
    synth = LocalRun(out / "data" / gcfg.name)
    t = time.time()
    synthetic = fit("synthetic", budget.steps, [synth], synthetic_model)
    timing["train_s"] = round(time.time() - t, 1)
    per_fold: list[dict[str, Any]] = []
    report: dict[str, Any] = {}
    for f, lcfg, pipe in zip(split, lcfgs, pipes):
        repeat = max(1, round(real_share / (1.0 - real_share) * synthetic["images"] / max(1, len(f.labelled))))
        per_fold.append(_run_fold(f, cfg, capture, out, lcfg, pipe, label, fit, synth, synthetic, retrain_steps,
                                  score_threshold, tta, note, repeat))
        timing["folds"] = [p["timing_s"] for p in per_fold]
        report = _write_report(cfg, capture, out, budget, retrain_steps, arch, pretrained, score_threshold, tta, folds, synthetic,
                               data_run, per_fold, timing, time.time() - t0)
    return report


@dataclass(frozen=True)
class _Trainer:
    """Trains one detector at the budget's image size and batch; its row's `training`."""

    budget: Budget
    arch: str
    pretrained: str
    seed: int
    note: Callable[[str], None]

    def __call__(self, name: str, steps: int, sources: list[Any], folder: Path, init: Path | None = None) -> dict[str, Any]:
        from factory.backends.detector.config import TrainConfig
        from factory.backends.detector.engine import train

        b = self.budget
        tcfg = TrainConfig(arch=self.arch, pretrained=self.pretrained, steps=steps, batch=b.batch, min_size=b.min_size,
                           max_size=b.max_size, checkpoint_every=max(1, min(100, steps)), warmup_steps=max(1, min(50, steps // 10)),
                           seed=self.seed)

        def shown(step: int, total: int, loss: float, terms: dict, ips: float) -> None:
            if step % 25 == 0 or step == total:
                self.note(f"training {name}: step {step}/{total}, loss {loss:.3f}, {ips:.2f} images/s")

        res = train(tcfg, sources, folder, progress=shown, init=init)
        return {"model": folder.name, "from": init.name if init else f"{self.pretrained} backbone", "steps": res["steps"],
                "images": res["images"], "data": [s.name for s in sources], "final_loss": res["final_loss"]}


def _run_fold(f: Fold, cfg: SceneConfig, capture: Path, out: Path, lcfg: SceneConfig, pipe: LabelPipeline, label: Label,
              fit: _Trainer, synth: Any, synthetic: dict[str, Any], retrain_steps: int, score_threshold: float, tta: str,
              note: Callable[[str], None], repeat: int = 1) -> dict[str, Any]:
    """One fold: label the views it does not hold out, retrain on them (auto labels, the
    capture's own boxes) from the synthetic detector, evaluate all three on the held-out views.
    `repeat`: the labelled views' copies among the retraining samples."""
    from factory.backends.detector.data import LocalRun, ViewSubset, view_keys

    ft: dict[str, float] = {}
    note(f"fold {f.index}: labelling views {list(f.labelled)} with the synthetic detector (holding out {list(f.held_out)})")
    t = time.time()
    summary = label(lcfg, pipe, out / "labels")
    ft["label_s"] = round(time.time() - t, 1)
    labelled_run = out / "labels" / lcfg.name
    labels = _label_summary(label_report(capture, labelled_run, cfg.class_names, views=f.labelled), summary)
    note(f"fold {f.index}: {labels['poses_kept']} poses kept, {labels['poses_rejected']} rejected; labels "
         f"precision {labels['precision']:.2f}, recall {labels['recall']:.2f}")
    auto_src = LocalRun(labelled_run)  # rejected objects are ignore regions there, painted over in training
    gt_src = ViewSubset(LocalRun(capture), frozenset(f.labelled), tuple(cfg.class_names))
    synthetic_model = out / synthetic["model"]
    t = time.time()
    training = {"synthetic": synthetic,
                "auto": {**fit(f"fold {f.index} + auto", retrain_steps, [synth, *[auto_src] * repeat], out / f"model-fold{f.index}-auto",
                               synthetic_model), "capture_views": view_keys(auto_src.views())},
                "gt": {**fit(f"fold {f.index} + gt", retrain_steps, [synth, *[gt_src] * repeat], out / f"model-fold{f.index}-gt",
                             synthetic_model), "capture_views": gt_src.keys()}}
    ft["retrain_s"] = round(time.time() - t, 1)
    t = time.time()
    held = ViewSubset(LocalRun(capture), frozenset(f.held_out))
    rows = {}
    for det in DETECTORS:
        note(f"fold {f.index}: evaluating {TITLES[det]} on views {list(f.held_out)}")
        rows[det] = _evaluate(det, out / training[det]["model"], held, out / f"eval-fold{f.index}-{det}", score_threshold, tta,
                              training[det])
    ft["evaluate_s"] = round(time.time() - t, 1)
    return {"fold": f.index, "held_out_views": list(f.held_out), "labelled_views": list(f.labelled), "label_run": str(labelled_run),
            "labelled_view_copies": repeat,
            "rows": [rows[d] for d in DETECTORS], "differences": _differences(rows), "labels": labels, "timing_s": ft}


def _label_summary(rep: dict[str, Any], summary: dict[str, Any]) -> dict[str, Any]:
    kept = sum(1 for o in rep["objects"] if o["accepted"])
    return {"precision": rep["precision"], "recall": rep["share"], "labels": rep["labels"], "pairs": rep["pairs"],
            "matched": rep["iou_over_0.5"], "false_labels": rep["false_labels"], "poses_kept": kept,
            "poses_rejected": len(rep["objects"]) - kept, "registered": len(rep["objects"]), "label_failures": summary["failures"]}


def _evaluate(det: str, model_dir: Path, held: Any, out_dir: Path, score_threshold: float, tta: str, training: dict[str, Any]) -> dict[str, Any]:
    from factory.backends.detector.checkpoint import load_model
    from factory.backends.detector.evaluate import evaluate

    model, classes, _ = load_model(model_dir)
    images = len(held.views())
    rep = evaluate(model, classes, held, score_threshold=score_threshold, out_dir=out_dir, sample_images=images, tta=tta)
    return {"detector": det, "model": model_dir.name, "training": training, "images": rep["images"], "objects": rep["objects"],
            "hits": rep["hits"], "success_rate": rep["success_rate"], "AP": rep["AP"], "AP50": rep["AP50"],
            "per_class": {c: v["success_rate"] for c, v in rep["per_class"].items()}, "per_image": rep["per_image"],
            "detections_png": str(out_dir / "detections.png")}


def _differences(rows: dict[str, dict[str, Any]]) -> dict[str, dict[str, float]]:
    return {f"{a} - {b}": bootstrap_difference(rows[a]["per_image"], rows[b]["per_image"]) for a, b in DIFFERENCES}


def _pooled(per_fold: list[dict[str, Any]]) -> dict[str, Any]:
    """Every view once (each is held out in one fold): success over the merged per-view lists,
    AP and AP50 as the folds' mean; the label counts summed over the folds' label runs."""
    rows: dict[str, dict[str, Any]] = {}
    for i, det in enumerate(DETECTORS):
        fold_rows = [p["rows"][i] for p in per_fold]
        per_image = {k: v for r in fold_rows for k, v in r["per_image"].items()}
        hits, objects = sum(v[0] for v in per_image.values()), sum(v[1] for v in per_image.values())
        rows[det] = {"detector": det, "images": len(per_image), "objects": objects, "hits": hits,
                     "success_rate": hits / objects if objects else 0.0,
                     "AP_mean": float(np.mean([r["AP"] for r in fold_rows])), "AP50_mean": float(np.mean([r["AP50"] for r in fold_rows])),
                     "per_image": per_image}
    lab = [p["labels"] for p in per_fold]
    total = {k: sum(x[k] for x in lab) for k in ("labels", "pairs", "matched", "false_labels", "poses_kept", "poses_rejected", "registered")}
    labels = {**total, "precision": total["matched"] / total["labels"] if total["labels"] else 0.0,
              "recall": total["matched"] / total["pairs"] if total["pairs"] else 0.0}
    return {"rows": [rows[d] for d in DETECTORS], "differences": _differences(rows), "labels": labels}


def _write_report(cfg: SceneConfig, capture: Path, out: Path, budget: Budget, retrain_steps: int, arch: str, pretrained: str,
                  score_threshold: float, tta: str, folds: int, synthetic: dict[str, Any], data_run: dict[str, Any],
                  per_fold: list[dict[str, Any]], timing: dict[str, Any], seconds: float) -> dict[str, Any]:
    """selflearn_real.json / .md / .png from the folds so far."""
    stages = {f"{k}_s": round(sum(f[f"{k}_s"] for f in timing["folds"]), 1) for k in ("label", "retrain", "evaluate")}
    report = {"config": cfg.name, "capture": str(capture), "folds": folds, "budget": budget.__dict__, "retrain_steps": retrain_steps,
              "arch": arch, "pretrained": pretrained, "score_threshold": score_threshold, "tta": tta,
              "synthetic": {**synthetic, "data_run": data_run}, "per_fold": per_fold,
              "pooled": _pooled(per_fold) if len(per_fold) == folds else None,
              "timing_s": {"generate_s": timing["generate_s"], "train_s": timing["train_s"], **stages, "folds": timing["folds"]},
              "seconds": round(seconds, 1)}
    (out / "selflearn_real.json").write_text(json.dumps(report, indent=2))
    (out / "selflearn_real.md").write_text(_markdown(report))
    _sheet(per_fold, out / "selflearn_real.png")
    return report


def _table(rows: list[dict[str, Any]], pooled: bool) -> list[str]:
    ap = "AP (folds' mean) | AP50 (folds' mean)" if pooled else "AP | AP50"
    lines = [f"| detector | views | objects | success (IoU > 0.5) | {ap} |", "|---|---|---|---|---|---|"]
    for det, r in zip(DETECTORS, rows):
        a, a50 = (r["AP_mean"], r["AP50_mean"]) if pooled else (r["AP"], r["AP50"])
        lines.append(f"| {TITLES[det]} | {r['images']} | {r['objects']} | {r['success_rate']:.3f} | {a:.3f} | {a50:.3f} |")
    return lines


def _diff_lines(diffs: dict[str, dict[str, float]]) -> list[str]:
    return [f"- {k}: {d['difference']:+.3f} (95% paired bootstrap over {d['frames']} views: {d['low']:+.3f} .. {d['high']:+.3f})"
            for k, d in diffs.items()]


def _labels_line(lab: dict[str, Any]) -> str:
    return (f"Auto labels: precision {lab['precision']:.3f} ({lab['matched']}/{lab['labels']} at IoU > 0.5 with the capture's boxes), "
            f"recall {lab['recall']:.3f} ({lab['matched']}/{lab['pairs']}); {lab['false_labels']} labels of classes the view does "
            f"not show; poses kept {lab['poses_kept']}, rejected {lab['poses_rejected']} of {lab['registered']} registered.")


def _markdown(r: dict[str, Any]) -> str:
    s = r["synthetic"]
    text = [f"# Self-learning on {Path(r['capture']).name}: {r['folds']} folds over its views", "",
            f"Fold k holds out the views with view_index % {r['folds']} == k; the other views are labelled by pose estimation "
            "from the synthetic detector's boxes, and the detector is retrained on them.", "",
            f"- synthetic only: {s['steps']} steps from the {s['from']} on {s['images']} images of the `physics` generator "
            f"({s['data_run']['scenes']} scenes; budget {r['budget']}); trained once, the same in every fold",
            f"- + auto labels / + ground-truth labels: {r['retrain_steps']} steps from the synthetic detector's weights (fresh "
            "optimiser and schedule) on the synthetic images + the fold's labelled views (auto labels, or the capture's own boxes of "
            f"the same views), each view {', '.join(str(f['labelled_view_copies']) for f in r['per_fold'])} times a pass "
            "(per fold) so that they are about the asked share of the samples",
            "- auto-labelled views carry `ignore` regions for the objects whose pose was rejected: the trainer paints them over "
            "outside the labelled objects' masks, so a rejected object is neither an object nor background",
            f"- {r['arch']} ({r['pretrained']}), score >= {r['score_threshold']}, test-time augmentation: {r['tta']}; success: IoU > 0.5, "
            "right class", ""]
    if r["pooled"]:
        p = r["pooled"]
        text += ["## All views pooled", ""] + _table(p["rows"], True) + [""] + _diff_lines(p["differences"]) + ["", _labels_line(p["labels"]),
                                                                                                                "(summed over the folds' label runs)", ""]
    for f in r["per_fold"]:
        text += [f"## Fold {f['fold']}: held out views {f['held_out_views']}, labelled {f['labelled_views']}", ""]
        text += _table(f["rows"], False) + [""] + _diff_lines(f["differences"]) + ["", _labels_line(f["labels"]), ""]
    t = r["timing_s"]
    text += ["## Wall time", "", "| stage | s |", "|---|---|"] + [f"| {k[:-2]} | {t[k]:.1f} |" for k in
                                                                 ("generate_s", "train_s", "label_s", "retrain_s", "evaluate_s")]
    text += [f"| total | {r['seconds']:.1f} |", ""]
    return "\n".join(text)


def _sheet(per_fold: list[dict[str, Any]], path: Path, max_width: int = 1280) -> None:
    """Per fold, its held-out views with the synthetic-only detector's detections above those of
    the detector retrained on the auto labels (each evaluation's detections.png: green hit, red
    miss, yellow false positive)."""
    from factory.sheet import write_png

    sheets = [(f, det, row, cv2.imread(row["detections_png"])) for f in per_fold for det, row in zip(DETECTORS, f["rows"])
              if det != "gt" and Path(row["detections_png"]).is_file()]
    if not sheets:
        return
    width = min(max_width, max(s.shape[1] for *_, s in sheets))
    parts = []
    for f, det, row, bgr in sheets:
        img = np.ascontiguousarray(bgr[..., ::-1])
        if img.shape[1] != width:
            img = cv2.resize(img, (width, max(1, round(img.shape[0] * width / img.shape[1]))), interpolation=cv2.INTER_AREA)
        bar = np.full((28, width, 3), 255, np.uint8)
        cv2.putText(bar, f"fold {f['fold']}, held-out views {f['held_out_views']}: {TITLES[det]} (success {row['success_rate']:.2f})",
                    (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        parts += [bar, img]
    write_png(path, np.vstack(parts))
