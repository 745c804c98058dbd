"""Factory benchmarks (run on demand; prints JSON). Targets, not assertions:
- dispatch >= 5,000 no-op jobs/s claim-to-ack on loopback with 2 workers, and >= 2,000 jobs/s
  when every result also writes a small artifact to the MCAP store (fsynced before its ack)
- `factory up` images/s with 1 and 2 workers vs the same handlers in a plain loop
  (overhead <= 5%, 2 workers >= 1.8x 1 worker on 2 cores)
- coordinator and worker peak RSS over 1,000 scenes (growth <= 10% after warm-up)
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from factory.coordinator import Coordinator  # noqa: E402
from factory.pipelines.generate import GeneratePipeline, NoopPipeline  # noqa: E402
from factory.scene.load import parse_config  # noqa: E402

BENCH_SCENE = {
    "name": "bench", "seed": 3, "num_scenes": 20,
    "objects": [{"builtin": n} for n in ("duck", "mug", "lego", "jenga", "soccerball", "random_000")],
    "surface": {"kind": "table", "size": [0.4, 0.4, 0.05]},
    "camera": {"fx": 615.0, "fy": 615.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480},
    "cameras": {"look_at": [{"eye": [0.5, 0.0, 0.5], "target": [0, 0, 0]}, {"eye": [0.0, 0.5, 0.5], "target": [0, 0, 0]},
                            {"eye": [-0.5, 0.0, 0.5], "target": [0, 0, 0]}, {"eye": [0.0, -0.5, 0.5], "target": [0, 0, 0]}]},
    "scene": {"objects": [6, 6]},
}


def endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def workers(ep: str, n: int, kinds: str, batch_max: int = 32) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-m", "factory.cli", "worker", "--connect", ep, "--kinds", kinds,
                              "--exit-when-done", "--id", f"bench-{i}", "--batch-max", str(batch_max)], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for i in range(n)]


def bench_dispatch(n_jobs: int, n_workers: int, batch_max: int = 32, store: bool = False) -> dict:
    cfg = parse_config(dict(BENCH_SCENE, name="bench-noop"))
    dt = timed_run(cfg, n_workers, "noop", NoopPipeline(n_jobs, store=store), batch_max=batch_max)
    return {"jobs": n_jobs, "workers": n_workers, "batch_max": batch_max, "mcap_writes": store, "seconds": round(dt, 3),
            "jobs_per_s": round(n_jobs / dt, 1)}


def timed_run(cfg, n_workers: int, kinds: str, pipeline=None, batch_max: int = 32) -> float:  # type: ignore[no-untyped-def]
    """Seconds from the first claim to the end of the run (worker start-up is not counted)."""
    with tempfile.TemporaryDirectory() as tmp:
        ep = endpoint()
        with Coordinator(cfg, Path(tmp), listen=[ep], pipeline=pipeline) as coord:
            procs = workers(ep, n_workers, kinds, batch_max)
            while not any(c.get("leased") or c.get("done") for c in coord.table.counts().values()):
                time.sleep(0.001)
            t0 = time.perf_counter()
            coord.wait(poll_s=0.005)
            dt = time.perf_counter() - t0
            for p in procs:
                p.wait(timeout=30)
    return dt


def up_config(path: str | None, scenes: int, name: str):  # type: ignore[no-untyped-def]
    """The benchmark scene (or a TOML configuration, e.g. examples/lmo.toml) with `scenes` scenes."""
    from factory.scene.load import load_config

    if path:
        return load_config(path, overrides={"name": name, "num_scenes": scenes})
    return parse_config(dict(BENCH_SCENE, name=name, num_scenes=scenes))


def in_process_loop(cfg) -> float:  # type: ignore[no-untyped-def]
    """images/s of the same handlers called in a plain loop (no queue, no store)."""
    from factory.handlers import render, simulate
    from factory.scene.spec import SceneConfig
    from schemas import physim_pb2 as pbm

    ctx: dict = {}
    render.warm_up(ctx)  # the same warm-up a worker does before its first claim
    t0 = time.perf_counter()
    for i in range(cfg.num_scenes):
        job = pbm.Job(payload=pbm.SimulateJob(config_json=cfg.to_json(), scene_index=i).SerializeToString())
        scene = pbm.SceneState.FromString(simulate.handle(job, ctx))
        render.handle(pbm.Job(payload=pbm.RenderJob(config_json=SceneConfig.to_json(cfg), scene=scene).SerializeToString()), ctx)
    return cfg.num_scenes * len(cfg.cameras) / (time.perf_counter() - t0)


def bench_up(cfg, n_workers: int) -> dict:  # type: ignore[no-untyped-def]
    dt = timed_run(cfg, n_workers, "simulate,render")
    images = cfg.num_scenes * len(cfg.cameras)
    return {"workers": n_workers, "images": images, "seconds": round(dt, 2), "images_per_s": round(images / dt, 2)}


def bench_rss(scenes: int) -> dict:
    small = dict(BENCH_SCENE, name="bench-rss", num_scenes=scenes, scene={"objects": [2, 3]},
                 camera={"fx": 150.0, "fy": 150.0, "cx": 79.5, "cy": 59.5, "width": 160, "height": 120},
                 cameras={"look_at": [{"eye": [0.5, 0.0, 0.5], "target": [0, 0, 0]}]})
    cfg = parse_config(small)
    samples: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        ep = endpoint()
        me = psutil.Process()
        with Coordinator(cfg, Path(tmp), listen=[ep], shard_bytes=64 * 1024 * 1024, pipeline=GeneratePipeline(cfg)) as coord:
            procs = workers(ep, 2, "simulate,render")
            ps = [psutil.Process(p.pid) for p in procs]
            marks = {int(scenes * f) for f in (0.1, 0.25, 0.5, 0.75, 1.0)}
            while not coord.is_done():
                done = coord.table.counts().get("render", {}).get("done", 0)
                if done in marks:
                    marks.discard(done)
                    samples.append({"scenes": done, "coordinator_mb": round(me.memory_info().rss / 2**20, 1),
                                    "workers_mb": [round(p.memory_info().rss / 2**20, 1) for p in ps if p.is_running()]})
                time.sleep(0.01)
            samples.append({"scenes": scenes, "coordinator_mb": round(me.memory_info().rss / 2**20, 1),
                            "workers_mb": [round(p.memory_info().rss / 2**20, 1) for p in ps if p.is_running()]})
            for p in procs:
                p.wait(timeout=30)
    warm = samples[0]
    last = samples[-1]
    return {"scenes": scenes, "samples": samples,
            "coordinator_growth_pct": round(100 * (last["coordinator_mb"] / warm["coordinator_mb"] - 1), 1),
            "worker_growth_pct": [round(100 * (b / a - 1), 1) for a, b in zip(warm["workers_mb"], last["workers_mb"])]
            if last["workers_mb"] else None}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=5000)
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--rss-scenes", type=int, default=1000)
    ap.add_argument("--up-config", help="measure `up` on this TOML configuration (e.g. examples/lmo.toml) instead of the built-in scene")
    ap.add_argument("--only", choices=["dispatch", "up", "rss"])
    args = ap.parse_args()
    out: dict = {"machine": f"{psutil.cpu_count()} cpus"}
    if args.only in (None, "dispatch"):
        out["dispatch"] = bench_dispatch(args.jobs, 2)
        out["dispatch_unbatched"] = bench_dispatch(args.jobs, 2, batch_max=1)
        out["dispatch_mcap_writes"] = bench_dispatch(args.jobs, 2, store=True)
    if args.only in (None, "up"):
        loop = in_process_loop(up_config(args.up_config, args.scenes, "bench-loop"))
        one = bench_up(up_config(args.up_config, args.scenes, "bench-up-1"), 1)
        two = bench_up(up_config(args.up_config, args.scenes, "bench-up-2"), 2)
        per_core = two["images_per_s"] / min(2, psutil.cpu_count() or 2)
        out["images_per_s"] = {"config": args.up_config or "built-in (tabletop objects, 640x480, 4 views)",
                               "in_process_loop": round(loop, 2), "workers_1": one, "workers_2": two,
                               "images_per_s_per_core_2_workers": round(per_core, 2),
                               "overhead_1_worker_pct": round(100 * (1 - one["images_per_s"] / loop), 1),
                               "speedup_2_vs_1": round(two["images_per_s"] / one["images_per_s"], 2)}
    if args.only in (None, "rss"):
        out["rss"] = bench_rss(args.rss_scenes)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
