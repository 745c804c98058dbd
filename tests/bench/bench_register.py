"""Registration benchmarks (run on demand; prints JSON): per method, seconds per object (cloud
fusion share + registration + scoring + projection into every view) on the real APC shelf scene
(ground-truth boxes, all 15 views) and the real LM-O frame (8 objects, one view), and the
label-projection time: ray-casting one accepted pose into one view, and building one view's
auto labels and mask.

    OMP_NUM_THREADS=1 .venv/bin/python tests/bench/bench_register.py [--method lcp-hypotheses] [--skip-apc] [--threads 2] [--repeat 2]

`--threads`: the objects searched this many at a time, each on this many threads (a register
worker's `--threads`); an object's seconds are then its share of the capture's registration
wall time, so that their sum is that time;
`--repeat`: label each capture this many times in the process and report each pass (the first
pays the process's one-off costs: numba's cache load, open3d's first calls), as a long-lived
worker meets them only once.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))
from factory.backends.register.estimate import ObjectResult, view_labels  # noqa: E402
from factory.backends.register.projection import project  # noqa: E402
from factory.experiments.importers import import_apc, import_bop  # noqa: E402
from factory.experiments.table3 import bop_symmetries, captures_from_run, object_errors  # noqa: E402
from factory.geometry.registration import METHODS, RegisterParams  # noqa: E402
from factory.handlers.capture import Models, gt_boxes, label_views, load_background, to_view  # noqa: E402
from factory.scene.load import load_config  # noqa: E402
from factory.scene.spec import SceneConfig  # noqa: E402
from factory.store.dataset import read_views  # noqa: E402
from factory.store.reader import read_metadata  # noqa: E402

APC_MODELLED = ("creativity_chenille_stems", "kleenex_tissue_box", "laugh_out_loud_joke_book")
LMO_NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}


def projection_times(models: Models, images: list[Any], results: list[ObjectResult], params: RegisterParams, repeats: int = 3) -> dict[str, Any]:
    """Median ms to ray-cast one posed model into one view, and to build one view's labels."""
    views = [to_view(v) for v in images]
    posed = [r for r in results if r.T_world_obj is not None]
    cast = []
    for _ in range(repeats):
        for r in posed:
            for v in views:
                t = time.perf_counter()
                project(models.casters[r.class_name], v.K, v.T_world_cam, r.T_world_obj, v.depth_m, params.visible_tol_m)  # type: ignore[arg-type]
                cast.append(time.perf_counter() - t)
    lab = []
    for _ in range(repeats):
        for v in views:
            t = time.perf_counter()
            view_labels(0, v, results, params)
            lab.append(time.perf_counter() - t)
    return {"project_ms_per_object_view": round(1000 * float(np.median(cast)), 2) if cast else None,
            "view_labels_ms_per_view": round(1000 * float(np.median(lab)), 2)}


def bench_capture(name: str, cfg: SceneConfig, images: list[Any], boxes: dict, params: RegisterParams, methods: list[str],
                  background: np.ndarray | None, truth: dict[str, tuple[np.ndarray, ...]] | None,
                  symmetries: dict[str, list[np.ndarray]] | None = None, threads: int = 1, repeat: int = 1) -> dict[str, Any]:
    t = time.perf_counter()
    models = Models(cfg, params.voxel_m, params.seed)
    out: dict[str, Any] = {"capture": name, "views": len(images), "objects": len(models.models),
                           "models_s": round(time.perf_counter() - t, 2), "methods": []}
    for m in methods:
        p = replace(params, method=m)
        passes = []
        for _ in range(repeat):
            t = time.perf_counter()
            results, _ = label_views(cfg, models, 0, images, boxes, p, background, threads=threads)
            passes.append(time.perf_counter() - t)
        wall = passes[-1]
        row: dict[str, Any] = {"method": m, "threads": threads, "wall_s": round(wall, 2), "wall_s_per_pass": [round(x, 2) for x in passes],
                               "s_per_object_mean": round(float(np.mean([r.seconds for r in results])), 3),
                               "accepted": sum(r.accepted for r in results),
                               "per_object": {r.class_name: {"s": round(r.seconds, 3), "accepted": r.accepted, "points": len(r.cloud)} for r in results}}
        if truth:
            for r in results:
                if r.T_world_obj is not None and r.class_name in truth:
                    rot, trans = object_errors(r.T_world_obj, truth[r.class_name], (symmetries or {}).get(r.class_name, ()))
                    row["per_object"][r.class_name].update(rot_deg=round(rot, 1), trans_m=round(trans, 4))
        row.update(projection_times(models, images, results, p))
        out["methods"].append(row)
    return out


def apc(tmp: Path, params: RegisterParams, methods: list[str], **timing: int) -> dict[str, Any]:
    run = tmp / "apc-real"
    import_apc(SHARED / "apc" / "shelf-scene-0000", run)
    cfg = load_config(ROOT / "examples" / "apc_shelf.toml")
    cfg = replace(cfg, objects=tuple(o for o in cfg.objects if o.class_name in APC_MODELLED))
    images = [v for _, v in sorted(read_views(run).items())]
    T_bin = tuple(json.loads(read_metadata(run)["physim.run"]["T_world_bin"]))
    p = replace(params, background_cloud=str(SHARED / "apc" / "bins" / "binB.ply"), background_T_world=T_bin)
    background = load_background(p.background_cloud, p.background_T_world)
    return bench_capture("apc shelf-scene-0000", cfg, images, gt_boxes(images, list(APC_MODELLED)), p, methods, background, None,
                         **timing)


def lmo(tmp: Path, params: RegisterParams, methods: list[str], **timing: int) -> dict[str, Any]:
    run = tmp / "lmo-real"
    import_bop(SHARED / "lmo" / "test" / "000002", run)
    cfg = load_config(ROOT / "examples" / "lmo.toml")
    (cap,) = [c for c in captures_from_run(cfg, run) if np.frombuffer(c.views[0].depth_mm, "<u2").any()]
    images = list(cap.views)
    sym = bop_symmetries(SHARED / "lmo" / "models" / "models_info.json", LMO_NAMES)
    return bench_capture(f"lmo 000002 scene {cap.scene_index}", cfg, images, gt_boxes(images, cfg.class_names), params, methods, None,
                         dict(cap.poses_world), sym, **timing)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", action="append", choices=METHODS, help="only these methods (default: all)")
    ap.add_argument("--voxel-m", type=float, default=RegisterParams.voxel_m)
    ap.add_argument("--lmo-crop", default="auto", help="crop for the LM-O frame (auto = plane: no camera poses)")
    ap.add_argument("--skip-apc", action="store_true")
    ap.add_argument("--skip-lmo", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="each object's search on this many threads")
    ap.add_argument("--repeat", type=int, default=1, help="label each capture this many times; the last pass is reported")
    a = ap.parse_args()
    timing = {"threads": max(1, a.threads), "repeat": max(1, a.repeat)}
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # RANSAC warnings would go to stdout, into the JSON
    methods = a.method or list(METHODS)
    params = RegisterParams(voxel_m=a.voxel_m)
    out: dict[str, Any] = {"omp_threads": os.environ.get("OMP_NUM_THREADS", ""), "cpus": os.cpu_count(), "results": []}
    with tempfile.TemporaryDirectory() as d:
        if not a.skip_apc:
            out["results"].append(apc(Path(d), params, methods, **timing))
        if not a.skip_lmo:
            out["results"].append(lmo(Path(d), replace(params, crop=a.lmo_crop), methods, **timing))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
