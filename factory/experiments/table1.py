"""The paper's Table I: training sets from four generators at equal size, one detector each
with the same budget, evaluated on real images.

Every training set is a run of the factory (`factory up --pipeline NAME`: a coordinator and
its workers, crash-safe, inspectable), made by the pipelines of `factory.pipelines.generate`:
`physics` (physics-aware piles, fixed light), `physics_light` (with lighting randomisation),
`uniform` (objects rendered alone in random poses, pasted at random places on surface
renders), and `test_distribution` (piles seen by cameras solved so that objects appear at the
real frames' object-in-camera poses: the upper bound). Each detector is evaluated on the real
run; physics-aware minus uniform comes with a paired bootstrap interval over frames.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from factory.errors import FactoryError
from factory.geometry.reference import matches_reference  # noqa: F401 - re-exported for callers and tests
from factory.metrics import bootstrap_difference
from factory.pipelines.generate import GeneratePipeline, make_pipeline
from factory.scene.spec import SceneConfig

METHODS = ("physics", "uniform", "physics_light", "test_distribution")
TABLE_ORDER = ("uniform", "physics", "physics_light", "test_distribution")


@dataclass(frozen=True)
class Budget:
    scenes: int  # per training set, for a rig of 4 views; `for_views` keeps the images equal
    steps: int
    min_size: int
    max_size: int
    batch: int = 4

    def for_views(self, views: int) -> Budget:
        """The scenes that make the same number of images (scenes x 4) with `views` cameras a
        scene: 150 scenes of LM-O's 4 views and 40 of the APC shelf's 15 are both 600 images."""
        return replace(self, scenes=max(1, -(-self.scenes * 4 // max(1, views))))


BUDGETS = {
    "smoke": Budget(scenes=3, steps=8, min_size=240, max_size=320, batch=2),
    "small": Budget(scenes=60, steps=400, min_size=360, max_size=480),
    # about 1 h 45 min on a 2-core CPU: 4 x (600 images: 150 scenes x 4 views, 360 steps of 4 images at 480 px)
    "cpu": Budget(scenes=150, steps=360, min_size=480, max_size=640),
    "full": Budget(scenes=1000, steps=20000, min_size=480, max_size=640, batch=8),
}

# Generates one training set: (config, pipeline, data folder) -> the run's summary.
Generate = Callable[[SceneConfig, GeneratePipeline, Path], dict[str, Any]]


def _paired(rows: dict[str, dict[str, Any]], a: str, b: str) -> dict[str, float] | None:
    if a not in rows or b not in rows:
        return None
    return bootstrap_difference(rows[a]["per_image"], rows[b]["per_image"])


def run_table1(cfg: SceneConfig, real_run: Path, out: Path, budget: Budget, generate: Generate, *,
               score_threshold: float = 0.5, arch: str | None = None, pretrained: str = "imagenet",
               methods: tuple[str, ...] = METHODS, progress: Any = None, white_balance: float = 0.0,
               reference_run: Path | None = None, tta: str = "none", evaluate_only: bool = False) -> dict[str, Any]:
    """Table I. `reference_run`: the 6D poses test_distribution aims its cameras at (default the
    real run's own ground truth; for a real run without any, e.g. the APC shelf scene, a
    `factory label` run of it: poses found by registration). `tta`: test-time augmentation of
    the evaluation (factory.backends.detector.engine.predict). `evaluate_only`: the training sets and
    detectors of an earlier Table I in `out` are evaluated again (e.g. with another `tta`); its
    generation and training rows and times are kept."""
    from factory.backends.detector.checkpoint import load_model
    from factory.backends.detector.config import DEFAULT_ARCH
    from factory.backends.detector.data import LocalRun
    from factory.backends.detector.engine import TrainConfig, train
    from factory.backends.detector.evaluate import evaluate

    out.mkdir(parents=True, exist_ok=True)
    base = replace(cfg, num_scenes=budget.scenes)
    t0 = time.time()
    timing: dict[str, dict[str, float]] = {}
    rows: dict[str, dict[str, Any]] = {}
    data_runs: dict[str, Any] = {}

    def note(msg: str) -> None:
        if progress:
            progress(msg)

    pipes = {m: make_pipeline(base, m, reference_run=reference_run or real_run) for m in methods}  # bad input fails before any job
    real_hist = _real_visibility(real_run, reference_run)
    earlier = _earlier_table(out, methods) if evaluate_only else None
    for method in methods:
        gcfg, pipe = pipes[method]
        if earlier is not None:  # its training set and detector as they are
            row, data_runs[method], timing[method] = earlier[method]
        else:
            note(f"generating: {method}")
            t = time.time()
            summary = generate(gcfg, pipe, out / "data")
            data_runs[method] = summary
            timing[method] = {"generate_s": round(time.time() - t, 1)}
            note(f"training: {method}")
            t = time.time()
            tcfg = TrainConfig(arch=arch or DEFAULT_ARCH, pretrained=pretrained, steps=budget.steps, batch=budget.batch,
                               min_size=budget.min_size, max_size=budget.max_size, checkpoint_every=max(1, min(100, budget.steps)),
                               warmup_steps=max(1, min(50, budget.steps // 10)), seed=cfg.seed, white_balance=white_balance)
            def shown(step: int, total: int, loss: float, terms: dict, ips: float, method: str = method) -> None:
                if step % 25 == 0 or step == total:
                    note(f"training {method}: step {step}/{total}, loss {loss:.3f}, {ips:.2f} images/s")

            res = train(tcfg, [LocalRun(out / "data" / gcfg.name)], out / f"model-{method}", progress=shown)
            timing[method]["train_s"] = round(time.time() - t, 1)
            row = {"method": method, "run": gcfg.name, "training_images": res["images"], "steps": res["steps"],
                   "final_loss": res["final_loss"], "train_images_per_s": res["images_per_s"]}
            if method == "test_distribution":
                row["reference_matches"] = data_runs[method].get("reference_matches")
        model, classes, _ = load_model(out / f"model-{method}")
        note(f"evaluating: {method}")
        t = time.time()
        rep = evaluate(model, classes, LocalRun(real_run), score_threshold=score_threshold, out_dir=out / f"eval-{method}", tta=tta)
        timing[method]["evaluate_s"] = round(time.time() - t, 1)
        rows[method] = {**row, "success_rate": rep["success_rate"], "AP": rep["AP"], "AP50": rep["AP50"],
                        "per_class": {c: v["success_rate"] for c, v in rep["per_class"].items()},
                        "ms_per_image": rep["ms_per_image"], "per_image": rep["per_image"]}
        report = _write_report(cfg, real_run, real_hist, out, budget, rows, timing, data_runs, score_threshold,
                               arch or DEFAULT_ARCH, pretrained, time.time() - t0, tta)
    return report


def _earlier_table(out: Path, methods: tuple[str, ...]) -> dict[str, tuple[dict[str, Any], Any, dict[str, float]]]:
    """Per method of a finished Table I in `out`: its row, its training set's summary and its times."""
    path = out / "table1.json"
    if not path.is_file():
        raise FactoryError(f"{out}: no table1.json to evaluate again (run the Table I there first)")
    prev = json.loads(path.read_text())
    rows = {r["method"]: r for r in prev.get("rows", [])}
    missing = [m for m in methods if m not in rows or not (out / f"model-{m}").is_dir()]
    if missing:
        raise FactoryError(f"{path}: no finished row and model-<method> folder for {', '.join(missing)}")
    return {m: (rows[m], prev["data_runs"][m], dict(prev["timing_s"][m])) for m in methods}


def _write_report(cfg: SceneConfig, real_run: Path, real_hist: dict[str, Any], out: Path, budget: Budget, rows: dict[str, dict[str, Any]],
                  timing: dict[str, dict[str, float]], data_runs: dict[str, Any], score_threshold: float, arch: str,
                  pretrained: str, seconds: float, tta: str = "none") -> dict[str, Any]:
    """table1.json / .md / .png from the rows so far (written after every method)."""
    ordered = [rows[m] for m in TABLE_ORDER if m in rows]
    diffs = {f"{a} - uniform": _paired(rows, a, "uniform") for a in ("physics", "physics_light", "test_distribution")}
    diffs = {k: v for k, v in diffs.items() if v is not None}
    best = max(ordered, key=lambda r: r["success_rate"]) if ordered else None
    report = {"config": cfg.name, "real_run": str(real_run), "budget": budget.__dict__, "arch": arch, "pretrained": pretrained,
              "render_backend": cfg.render.backend, "score_threshold": score_threshold, "tta": tta, "rows": [{k: v for k, v in r.items() if k != "per_image"} for r in ordered],
              "differences": diffs, "best": best["method"] if best else None, "timing_s": timing,
              "data_runs": data_runs, "seconds": round(seconds, 1),
              "paper": {"uniform": 0.31, "physics": "0.64-0.70", "physics_light": "0.64-0.79", "self_learning": 0.82},
              "real_visib_fract_histogram": real_hist}
    lines = ["| method | training images | steps | success rate (IoU > 0.5) | AP | AP50 | worst class |", "|---|---|---|---|---|---|---|"]
    for r in ordered:
        worst = min(r["per_class"].items(), key=lambda kv: kv[1]) if r["per_class"] else ("-", 0.0)
        lines.append(f"| {r['method']} | {r['training_images']} | {r['steps']} | {r['success_rate']:.3f} | {r['AP']:.3f} | "
                     f"{r['AP50']:.3f} | {worst[0]} {worst[1]:.2f} |")
    text = (f"# Table I on {real_run.name}\n\nbudget {budget}, {arch} ({pretrained}), score >= {score_threshold}, "
            f"render backend: {cfg.render.backend}, test-time augmentation: {tta}\n\n" + "\n".join(lines) + "\n")
    if best:
        text += f"\nBest: **{best['method']}** at {best['success_rate']:.3f} success.\n"
    for k, d in diffs.items():
        text += f"\n{k}: {d['difference']:+.3f} (95% bootstrap over {d['frames']} frames: {d['low']:+.3f} .. {d['high']:+.3f})"
    run = data_runs.get("test_distribution")
    if run is not None and "reference_matches" in run:
        text += (f"\n\ntest_distribution: {run['solved_cameras']} of {len(cfg.cameras) * budget.scenes} cameras solved from "
                 f"reference poses; {run['reference_matches']} of {run['objects']} settled objects seen at a reference pose "
                 "(15 deg / 5 cm)")
    hists = [(m, r["visib_fract_histogram"]) for m, r in data_runs.items() if "visib_fract_histogram" in r]
    if hists:
        text += "\n\nVisible fraction of the labelled objects (10 bins over 0..1, share of objects):\n\n| run | "
        text += " | ".join(f"{k / 10:.1f}" for k in range(10)) + " | mean |\n|---|" + "---|" * 11 + "\n"
        real_name = "real " + real_run.name if real_hist["source"] == "real" else \
            f"real {real_run.name} (registered poses of {real_hist['source']})"
        if real_hist["source"] is None:  # a capture without amodal masks and no label run of it
            text += f"| real {real_run.name} | " + " | ".join("-" for _ in range(10)) + " | not known |\n"
        for name, h in ([] if real_hist["source"] is None else [(real_name, real_hist["histogram"])]) + hists:
            tot = max(1, sum(h))
            mean = sum((k + 0.5) / 10 * c for k, c in enumerate(h)) / tot
            text += f"| {name} | " + " | ".join(f"{c / tot:.2f}" for c in h) + f" | {mean:.2f} |\n"
    (out / "table1.json").write_text(json.dumps(report, indent=2))
    classes = sorted({c for r in ordered for c in r["per_class"]})
    if classes:
        text += "\n\n| method | " + " | ".join(classes) + " |\n|---|" + "---|" * len(classes) + "\n"
        text += "\n".join(f"| {r['method']} | " + " | ".join(f"{r['per_class'].get(c, 0.0):.2f}" for c in classes) + " |"
                           for r in ordered) + "\n"
    (out / "table1.md").write_text(text)
    bar_chart(ordered, out / "table1.png")
    return report


def _real_visibility(real_run: Path, reference_run: Path | None = None) -> dict[str, Any]:
    """The real frames' visible-fraction histogram. A capture with visible masks only (the APC
    shelf scene: no amodal masks) has none: then a label run of it (`reference_run`, whose
    registered models give every object's whole silhouette) stands in, and `source` names it;
    `source` None: not known."""
    from factory.store.dataset import summarize

    for run, source in ((real_run, "real"), (reference_run, None)):
        if run is None:
            continue
        s = summarize(run)
        if sum(s["visib_fract_histogram"]):
            return {"histogram": s["visib_fract_histogram"], "mean": round(s["mean_visib_fract"], 3),
                    "source": source or run.name}
    return {"histogram": [0] * 10, "mean": None, "source": None}


def bar_chart(rows: list[dict[str, Any]], path: Path) -> None:
    """Method vs success rate and AP50, drawn with OpenCV."""
    from factory.sheet import write_png

    w, h, margin = 760, 420, 60
    img = np.full((h, w, 3), 255, np.uint8)
    n = len(rows)
    slot = (w - 2 * margin) / max(1, n)
    cv2.line(img, (margin, h - margin), (w - margin, h - margin), (0, 0, 0), 1)
    for k in range(0, 11, 2):
        y = int(h - margin - k / 10 * (h - 2 * margin))
        cv2.line(img, (margin - 4, y), (w - margin, y), (225, 225, 225), 1)
        cv2.putText(img, f"{k / 10:.1f}", (10, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i, r in enumerate(rows):
        for j, (key, color) in enumerate((("success_rate", (40, 120, 220)), ("AP50", (240, 150, 40)))):
            x0 = int(margin + i * slot + slot * (0.15 + 0.35 * j))
            bh = int(r[key] * (h - 2 * margin))
            cv2.rectangle(img, (x0, h - margin - bh), (x0 + int(slot * 0.3), h - margin), color, -1)
            cv2.putText(img, f"{r[key]:.2f}", (x0, h - margin - bh - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, r["method"], (int(margin + i * slot + 5), h - margin + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "success rate (IoU>0.5)", (margin, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (40, 120, 220), 1, cv2.LINE_AA)
    cv2.putText(img, "AP50", (margin + 230, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (240, 150, 40), 1, cv2.LINE_AA)
    write_png(path, img[..., ::-1])
