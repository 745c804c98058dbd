"""Scene benchmarks (run on demand; prints JSON). Targets, not assertions:
settle median <= 150 ms per scene of 6 objects; render <= 60 ms per 640x480 view with all
labels (EGL on the CPU); peak RSS; TinyRenderer for comparison."""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from factory.backends.physics.settle import settle  # noqa: E402
from factory.backends.render.renderer import Renderer  # noqa: E402
from factory.scene.load import load_config  # noqa: E402
from factory.scene.meshes import label_raster_mesh, prepare_asset, render_visual_obj  # noqa: E402


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench(config: Path, scenes: int, objects: int) -> dict:
    cfg = load_config(config)
    cfg = replace(cfg, scene=replace(cfg.scene, objects_min=objects, objects_max=objects) if objects else cfg.scene)
    for o in cfg.objects:  # asset preparation (mesh, texture, vhacd, decimated render and label meshes) is
        a = prepare_asset(o)  # cached on disk, once per model: not part of a scene's cost
        render_visual_obj(a, cfg.render.render_mesh_tolerance_mm)
        label_raster_mesh(a, cfg.render.label_mesh_tolerance_mm)
    settle(cfg, 10_000)  # warm the decomposition cache
    settle_ms, steps, kept = [], [], []
    settled = []
    for i in range(scenes):
        t = time.perf_counter()
        s = settle(cfg, i)
        settle_ms.append(1000 * (time.perf_counter() - t))
        steps.append(s.settle_steps)
        kept.append(len(s.objects))
        settled.append(s)
    out: dict = {"config": config.name, "scenes": scenes, "objects_per_scene": objects or "config",
                 "settle_ms_median": round(statistics.median(settle_ms), 1), "settle_ms_p90": round(sorted(settle_ms)[int(0.9 * len(settle_ms)) - 1], 1),
                 "settle_steps_median": statistics.median(steps), "objects_kept_mean": round(statistics.mean(kept), 2)}
    for backend in ("egl", "tiny"):
        with Renderer(backend) as r:
            r.render_scene(cfg, 0, settled[0].objects)  # warm-up
            t = time.perf_counter()
            n = 0
            for s in settled:
                n += len(r.render_scene(cfg, s.scene_index, s.objects))
            out[f"render_ms_per_view_{backend}"] = round(1000 * (time.perf_counter() - t) / n, 1)
    out["image"] = f"{cfg.intrinsics.width}x{cfg.intrinsics.height}"
    out["peak_rss_mb"] = round(peak_rss_mb(), 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=20)
    args = ap.parse_args()
    results = [bench(ROOT / "examples" / "tabletop.toml", args.scenes, 6), bench(ROOT / "examples" / "lmo.toml", args.scenes, 6)]
    print(json.dumps({"machine": "2 cpus, Mesa llvmpipe (EGL)", "results": results}))


if __name__ == "__main__":
    main()
