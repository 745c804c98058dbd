"""Cycles render cost on this machine (run on demand; prints JSON): seconds per view of one
settled scene of a configuration at its own image size, drawn by Cycles at 16 and 64 samples
with and without OpenImageDenoise, against the same views drawn by the pybullet renderer
(EGL here, the labels' renderer, which the cycles backend also runs). The first scene, with
Blender's start, is timed apart; then each setting renders the scene's views once.

    OMP_NUM_THREADS=1 .venv/bin/python tests/bench/bench_cycles.py [--config examples/lmo.toml] [--samples 16,64] [--threads 1] [--views N]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from factory.backends.blender import BlenderProcess, cycles_unavailable  # noqa: E402
from factory.backends.physics.settle import settle  # noqa: E402
from factory.backends.render.cycles import render_cycles  # noqa: E402
from factory.backends.render.renderer import Renderer  # noqa: E402
from factory.scene.load import load_config  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default=str(ROOT / "examples" / "lmo.toml"))
    ap.add_argument("--samples", default="16,64")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scene", type=int, default=0)
    ap.add_argument("--views", type=int, default=0, help="only the first N cameras (0: all)")
    a = ap.parse_args()
    why = cycles_unavailable()
    if why:
        sys.exit(f"cycles cannot run here: {why}")
    cfg = load_config(a.config)
    if a.views:
        cfg = replace(cfg, cameras=cfg.cameras[:a.views])
    scene = settle(cfg, a.scene)
    out = {"config": cfg.name, "size": [cfg.intrinsics.width, cfg.intrinsics.height], "views": len(cfg.cameras),
           "threads": a.threads, "cpus": os.cpu_count(), "omp_threads": os.environ.get("OMP_NUM_THREADS", ""), "rows": []}
    with Renderer("auto") as renderer:
        renderer.render_scene(cfg, a.scene, scene.objects)  # warm
        t = time.perf_counter()
        views = renderer.render_scene(cfg, a.scene, scene.objects)
        out["pybullet"] = {"renderer": renderer.backend, "s_per_view": round((time.perf_counter() - t) / len(views), 3)}
        with BlenderProcess() as blender:
            first = True
            for samples in (int(s) for s in a.samples.split(",")):
                for denoise in (False, True):
                    c = replace(cfg, render=replace(cfg.render, backend="cycles", cycles_samples=samples, cycles_denoise=denoise,
                                                    cycles_threads=a.threads))
                    if first:  # Blender starts, loads its kernels and the models
                        t = time.perf_counter()
                        render_cycles(c, a.scene, scene.objects, renderer, blender)
                        out["first_scene_with_blender_start_s"] = round(time.perf_counter() - t, 2)
                        first = False
                    t = time.perf_counter()
                    drawn = render_cycles(c, a.scene, scene.objects, renderer, blender)
                    per_view = (time.perf_counter() - t) / len(drawn)
                    out["rows"].append({"samples": samples, "denoise": denoise, "s_per_view": round(per_view, 2),
                                        "s_per_view_cycles_only": round(per_view - out["pybullet"]["s_per_view"], 2)})
                    print(json.dumps(out["rows"][-1]), file=sys.stderr)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
