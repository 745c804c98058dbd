"""Fleet benchmarks (run on demand; prints JSON). Targets, not assertions:
- security cost: no-op dispatch with 2 workers over TLS + username/password + the ACL (and the
  refusal counting that reads zenoh's log) vs plain TCP: <= 10% slower;
- load: 100,000 queued no-op jobs, 16 worker processes: coordinator RSS at 10k, 50k and 100k
  jobs done (bounded), the dispatch rate per window (steady) and `status` query latency
  (< 200 ms) throughout; `render-load` the same with real simulate + render jobs at 160x120,
  and the coordinator's RSS / USS once the workers have gone;
- churn: waves of real workers that come and go on one coordinator: RSS / USS after each wave
  (bounded: what a departed worker's shared memory held is released);
- asset fetch: MB/s of a mesh fetched from the coordinator over zenoh;
- store reads: a remote reader's latency for the index, one view and one scene, and views/s
  for a whole run, read through the coordinator over zenoh by the persistent index;
- inspect: `factory inspect` of a 100,000-view run (small images, 256 MB shards): the first
  summary reads every finished shard once, later ones read the kept per-shard statistics
  (target: seconds).

Each measurement runs in a process of its own (`--child MODE`): zenoh's log set-up and the
refusal counter are per process.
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

CFG = {"name": "fleet", "seed": 1, "num_scenes": 1, "objects": [{"builtin": "duck"}],
       "surface": {"kind": "table", "size": [0.4, 0.4, 0.05]},
       "camera": {"fx": 150.0, "fy": 150.0, "cx": 79.5, "cy": 59.5, "width": 160, "height": 120},
       "cameras": {"look_at": [{"eye": [0.5, 0.0, 0.5], "target": [0, 0, 0]}]}, "scene": {"objects": [1, 1]}}


def port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def spawn_workers(ep: str, n: int, zenoh_config: str | None, prefix: str, kinds: str = "noop") -> list[subprocess.Popen]:
    extra = ["--zenoh-config", zenoh_config] if zenoh_config else []
    return [subprocess.Popen([sys.executable, "-m", "factory.cli", "worker", "--connect", ep, "--kinds", kinds, "--exit-when-done",
                              "--id", f"{prefix}-{i}", *extra], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for i in range(n)]


def status_ms(session, run: str) -> float:  # type: ignore[no-untyped-def]
    from factory.queue import keys

    t0 = time.perf_counter()
    got = [r for r in session.get(keys.status(run), timeout=5.0) if r.ok is not None]
    dt = (time.perf_counter() - t0) * 1000
    return dt if got else float("inf")


def child_dispatch(n_jobs: int, n_workers: int, secure: str | None) -> dict:
    """No-op dispatch from the first claim to the last ack, plain or secure."""
    import zenoh

    from factory.queue.refusals import read_counts, start_counting
    from factory.queue.security import router_config

    tmp = Path(tempfile.mkdtemp(prefix="bench-fleet-"))
    zconf, refusals = None, None
    if secure:
        conf = router_config(Path(secure))
        (tmp / "router.json5").write_text(json.dumps(conf))
        zconf, refusals = str(tmp / "router.json5"), tmp / "refusals.json"
        start_counting(refusals)
    ep = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port()}"
    cfg = parse_config(dict(CFG, name="fleet-noop"))
    with Coordinator(cfg, tmp, listen=[ep], pipeline=NoopPipeline(n_jobs), zenoh_config=zconf, refusals_file=refusals) as coord:
        procs = spawn_workers(ep, n_workers, str(Path(secure) / "clients" / "worker.json5") if secure else None, "d")
        while not any(c.get("leased") or c.get("done") for c in coord.table.counts().values()):
            time.sleep(0.001)
        t0 = time.perf_counter()
        coord.wait(poll_s=0.005)
        dt = time.perf_counter() - t0
        for p in procs:
            p.wait(timeout=60)
        refused = read_counts(refusals)
    del zenoh
    return {"mode": "secure" if secure else "plain", "jobs": n_jobs, "workers": n_workers, "seconds": round(dt, 3),
            "jobs_per_s": round(n_jobs / dt, 1), "refused": refused}


def child_load(n_jobs: int, n_workers: int, real: bool = False) -> dict:
    """n_jobs queued no-op jobs (real: n_jobs / 2 scenes of simulate + render jobs at 160x120,
    one camera), n_workers processes: RSS, rate and status latency over time."""
    import zenoh

    from factory.queue.session import make_config

    tmp = Path(tempfile.mkdtemp(prefix="bench-load-"))
    ep = f"tcp/127.0.0.1:{port()}"
    cfg = parse_config(dict(CFG, name="fleet-render" if real else "fleet-load", num_scenes=max(1, n_jobs // 2)))
    me = psutil.Process()
    t_setup = time.perf_counter()
    n_jobs = 2 * cfg.num_scenes if real else n_jobs
    with Coordinator(cfg, tmp, listen=[ep], pipeline=None if real else NoopPipeline(n_jobs)) as coord:
        queued_s = time.perf_counter() - t_setup
        rss_queued = me.memory_info().rss / 2**20
        with zenoh.open(make_config(mode="client", connect=[ep])) as s:
            procs = spawn_workers(ep, n_workers, None, "load", "simulate,render" if real else "noop")
            marks = sorted({m for m in (10_000, 25_000, 50_000, 75_000, 100_000) if m <= n_jobs}
                           | {int(n_jobs * f) for f in (0.1, 0.25, 0.5, 0.75, 1.0)})
            samples, lat = [], []
            last_t, last_done = None, 0
            while marks:
                done = sum(c.get("done", 0) for c in coord.table.counts().values())
                lat.append(status_ms(s, coord.run))
                now = time.perf_counter()
                if last_t is None and done > 0:
                    last_t, last_done, t0 = now, done, now
                if done >= marks[0]:
                    # USS: the coordinator's own pages; RSS also counts the zenoh shared-memory segments of
                    # workers on this host (16 MB mapped per worker once their results arrive)
                    samples.append({"done": done, "coordinator_rss_mb": round(me.memory_info().rss / 2**20, 1),
                                    "coordinator_uss_mb": round(me.memory_full_info().uss / 2**20, 1),
                                    "jobs_per_s_window": round((done - last_done) / max(1e-9, now - last_t), 1),
                                    "status_ms_max_window": round(max(lat), 1), "status_ms_median_window": round(sorted(lat)[len(lat) // 2], 1)})
                    last_t, last_done, lat = now, done, []
                    while marks and done >= marks[0]:
                        marks.pop(0)
                time.sleep(0.05)
            total_s = time.perf_counter() - t0
            for p in procs:
                p.wait(timeout=120)
            time.sleep(2.0)  # the workers' sessions closed: what the coordinator holds on its own
            after_exit = {"coordinator_rss_mb": round(me.memory_info().rss / 2**20, 1),
                          "coordinator_uss_mb": round(me.memory_full_info().uss / 2**20, 1),
                          "coordinator_shared_mb": round(me.memory_full_info().shared / 2**20, 1)}
        images = coord.status()["images"]
    return {"jobs": n_jobs, "kind": "simulate+render 160x120" if real else "noop", "workers": n_workers,
            "enqueue_s": round(queued_s, 2), "rss_after_enqueue_mb": round(rss_queued, 1), "samples": samples,
            "after_workers_exit": after_exit,
            "jobs_per_s": round(n_jobs / total_s, 1), **({"images": images, "images_per_s": round(images / total_s, 1)} if real else {})}


def child_churn(waves: int, n_workers: int, wave_s: float) -> dict:
    """Workers that come and go: `waves` waves of n_workers real simulate + render workers, each
    stopped (SIGTERM) after wave_s seconds, on one coordinator; its RSS and USS after each wave
    (a local worker's zenoh shared-memory segment is mapped by the coordinator while it lives)."""
    import signal

    tmp = Path(tempfile.mkdtemp(prefix="bench-churn-"))
    ep = f"tcp/127.0.0.1:{port()}"
    cfg = parse_config(dict(CFG, name="fleet-churn", num_scenes=1_000_000))
    me = psutil.Process()
    waves_out = []
    with Coordinator(cfg, tmp, listen=[ep], pipeline=GeneratePipeline(cfg)) as coord:
        for wave in range(waves):
            procs = spawn_workers(ep, n_workers, None, f"churn{wave}", "simulate,render")
            time.sleep(wave_s)
            peak = me.memory_info().rss / 2**20
            for p in procs:
                p.send_signal(signal.SIGTERM)
            for p in procs:
                p.wait(timeout=60)
            time.sleep(2.0)
            info = me.memory_full_info()
            waves_out.append({"wave": wave, "done": sum(c.get("done", 0) for c in coord.table.counts().values()),
                              "rss_with_workers_mb": round(peak, 1), "rss_after_mb": round(info.rss / 2**20, 1),
                              "uss_after_mb": round(info.uss / 2**20, 1)})
    return {"waves": waves_out, "workers_per_wave": n_workers, "wave_s": wave_s}


def child_assets() -> dict:
    """MB/s of asset fetches over zenoh (the 8 LM-O models when ../shared/data is there)."""
    import shutil

    import zenoh

    from factory.queue.blobs import resolve
    from factory.queue.session import make_config
    from factory.scene.load import load_config

    lmo = ROOT / "examples" / "lmo.toml"
    cfg = load_config(lmo) if (ROOT.parent / "shared" / "data" / "lmo").is_dir() else parse_config(CFG)
    tmp = Path(tempfile.mkdtemp(prefix="bench-assets-"))
    ep = f"tcp/127.0.0.1:{port()}"
    import os

    os.environ["PHYSIM_CACHE"] = str(tmp / "cache")
    with Coordinator(cfg, tmp, listen=[ep], pipeline=GeneratePipeline(cfg)) as coord, zenoh.open(make_config(mode="client", connect=[ep])) as s:
        t0 = time.perf_counter()
        resolve(cfg, {"session": s}, coord.run)
        dt = time.perf_counter() - t0
        mb = coord.status()["assets"]["bytes"] / 2**20
        files = coord.status()["assets"]["served"]
    shutil.rmtree(tmp, ignore_errors=True)
    return {"config": cfg.name, "files": files, "mb": round(mb, 2), "seconds": round(dt, 3), "mb_per_s": round(mb / dt, 1)}


def child_inspect(n_views: int) -> dict:
    """A run of n_views single-view scenes (80x60 images, as the store writes them), then
    `factory inspect --json` on it: cold (every shard read) and warm (kept statistics)."""
    import numpy as np
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    from factory.store.writer import ShardWriter
    from schemas import physim_pb2 as pbm

    tmp = Path(tempfile.mkdtemp(prefix="bench-inspect-")) / "big"
    tmp.mkdir()
    rng = np.random.default_rng(0)
    mask = bytes(80 * 60 * 2)
    t0 = time.perf_counter()
    w = ShardWriter(tmp, metadata={"physim.run": {"run": "big", "class_names": json.dumps(["duck", "mug"])}})
    for i in range(n_views):
        ns = (i + 1) * 10**9
        objs = [pbm.ObjectLabel(class_name=c, class_id=k + 1, px_count_visib=50, px_count_all=80, visib_fract=0.625)
                for k, c in enumerate(("duck", "mug"))]
        w.write("/scene_state", pbm.SceneState(scene_index=i, settle_steps=120, settled=True), ns)
        w.write("/cam0/rgb", CompressedImage(format="png", data=rng.bytes(3000)), ns)  # (incompressible, as PNGs are)
        w.write("/cam0/depth", RawImage(width=80, height=60, encoding="16UC1", step=160, data=rng.bytes(80 * 60 * 2)), ns)
        w.write("/cam0/mask", RawImage(width=80, height=60, encoding="16UC1", step=160, data=mask), ns)
        w.write("/cam0/labels", pbm.ViewLabels(scene_index=i, view_index=0, objects=objs), ns)
        w.write("/provenance", pbm.Provenance(job_id=f"render-{i:06d}", index=i), ns)
        if i % 500 == 499:
            w.commit()
    w.finish()
    write_s = time.perf_counter() - t0
    size_mb = sum(p.stat().st_size for p in tmp.glob("shard-*.mcap")) / 2**20
    times = []
    for _ in range(3):  # cold, then warm twice
        t = time.perf_counter()
        out = subprocess.run([sys.executable, "-m", "factory.cli", "inspect", str(tmp), "--json"], cwd=ROOT,
                             capture_output=True, text=True, timeout=3600)
        times.append(round(time.perf_counter() - t, 2))
        summ = json.loads([x for x in out.stdout.splitlines() if x.startswith("{")][-1])
        assert summ["images"] == n_views and summ["scenes_rendered"] == n_views, summ["images"]
    ep = f"tcp/127.0.0.1:{port()}"  # the same run read through a coordinator's store API (serve_runs)
    serving = parse_config(dict(CFG, name="serving"))
    with Coordinator(serving, tmp.parent / "coord", listen=[ep], serve_runs={"big": tmp}, pipeline=GeneratePipeline(serving)):
        reads = remote_reads(ep, "big", n_views, 1, 200, every=False)
    import shutil

    shutil.rmtree(tmp.parent, ignore_errors=True)
    return {"views": n_views, "shards": len(summ["shards"]), "mb": round(size_mb, 1), "write_s": round(write_s, 1),
            "inspect_cold_s": times[0], "inspect_warm_s": times[1:], "views_per_commit": 500, "store_reads": reads}


def child_store_reads(n_scenes: int, samples: int) -> dict:
    """A real run of n_scenes scenes (simulate + render at 160x120, 4 cameras, 2 workers), then
    `remote_reads` of it while its coordinator still holds the last shard open."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-store-"))
    ep = f"tcp/127.0.0.1:{port()}"
    cams = [{"eye": [0.5 * x, 0.5 * y, 0.5], "target": [0, 0, 0]} for x, y in ((1, 0), (0, 1), (-1, 0), (0, -1))]
    cfg = parse_config(dict(CFG, name="fleet-store", num_scenes=n_scenes, cameras={"look_at": cams}))
    with Coordinator(cfg, tmp, listen=[ep], pipeline=GeneratePipeline(cfg)) as coord:
        procs = spawn_workers(ep, 2, None, "store", "simulate,render")
        coord.wait(poll_s=0.05)
        for p in procs:
            p.wait(timeout=120)
        got = remote_reads(ep, coord.run, n_scenes, 4, samples)
    import shutil

    shutil.rmtree(tmp, ignore_errors=True)
    return {"scenes": n_scenes, **got}


def remote_reads(ep: str, run: str, n_scenes: int, n_views: int, samples: int, every: bool = True) -> dict:
    """A remote reader over zenoh (factory/backends/detector/data.py's RemoteRun, as a trainer on another
    host reads): the index, single views and whole scenes at random, and every view."""
    import random

    import zenoh

    from factory.backends.detector.data import RemoteRun
    from factory.queue.session import make_config

    with zenoh.open(make_config(mode="client", connect=[ep])) as s:
        reader = RemoteRun(s, run)

        def timed(fn) -> float:  # type: ignore[no-untyped-def]
            t = time.perf_counter()
            fn()
            return 1000 * (time.perf_counter() - t)

        index_ms = timed(reader.index)
        rng = random.Random(0)
        view_ms = sorted(timed(lambda: reader.view(rng.randrange(n_scenes), rng.randrange(n_views))) for _ in range(samples))
        scene_ms = sorted(timed(lambda: reader.scene_views(rng.randrange(n_scenes))) for _ in range(samples))
        out = {"index_ms": round(index_ms, 1),
               "view_ms": {"median": q(view_ms, 0.5), "p90": q(view_ms, 0.9), "max": round(view_ms[-1], 2)},
               f"scene_of_{n_views}_views_ms": {"median": q(scene_ms, 0.5), "p90": q(scene_ms, 0.9), "max": round(scene_ms[-1], 2)}}
        if every:
            t = time.perf_counter()
            n = len(reader.views())
            all_s = time.perf_counter() - t
            out.update(views=n, every_view_s=round(all_s, 2), views_per_s=round(n / all_s, 1))
    return out


def q(xs: list[float], f: float) -> float:
    return round(xs[min(len(xs) - 1, int(f * len(xs)))], 2)


def run_child(*args: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", *args], cwd=ROOT, capture_output=True, text=True, timeout=3600)
    lines = [x for x in out.stdout.splitlines() if x.startswith("{")]
    if out.returncode != 0 or not lines:
        raise SystemExit(f"child {args} failed ({out.returncode}):\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}")
    return json.loads(lines[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=5000, help="no-op jobs per dispatch measurement")
    ap.add_argument("--load-jobs", type=int, default=100_000)
    ap.add_argument("--load-workers", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=2, help="alternating plain/secure dispatch runs")
    ap.add_argument("--inspect-views", type=int, default=100_000)
    ap.add_argument("--render-jobs", type=int, default=100_000, help="real simulate + render jobs of the render load")
    ap.add_argument("--churn-waves", type=int, default=8, help="waves of workers that come and go (churn)")
    ap.add_argument("--churn-workers", type=int, default=4, help="workers per churn wave")
    ap.add_argument("--churn-wave-s", type=float, default=12.0, help="seconds a churn wave works")
    ap.add_argument("--store-scenes", type=int, default=2000, help="scenes of the run the store reads are timed on")
    ap.add_argument("--only", choices=["security", "load", "render-load", "churn", "assets", "store-reads", "inspect"])
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        mode = args.child[0]
        if mode == "dispatch":
            print(json.dumps(child_dispatch(int(args.child[1]), 2, args.child[2] if len(args.child) > 2 else None)))
        elif mode == "load":
            print(json.dumps(child_load(int(args.child[1]), int(args.child[2]), len(args.child) > 3 and args.child[3] == "real")))
        elif mode == "churn":
            print(json.dumps(child_churn(int(args.child[1]), int(args.child[2]), float(args.child[3]))))
        elif mode == "assets":
            print(json.dumps(child_assets()))
        elif mode == "store-reads":
            print(json.dumps(child_store_reads(int(args.child[1]), int(args.child[2]))))
        elif mode == "inspect":
            print(json.dumps(child_inspect(int(args.child[1]))))
        sys.stdout.flush()
        return
    out: dict = {"machine": f"{psutil.cpu_count()} cpus"}
    if args.only in (None, "security"):
        from factory.queue.security import make_certs

        secure = Path(tempfile.mkdtemp(prefix="bench-secure-"))
        make_certs(secure)
        runs: dict[str, list[float]] = {"plain": [], "secure": []}
        for _ in range(args.repeat):
            runs["plain"].append(run_child("dispatch", str(args.jobs))["jobs_per_s"])
            r = run_child("dispatch", str(args.jobs), str(secure))
            runs["secure"].append(r["jobs_per_s"])
            assert not r["refused"], r["refused"]  # legitimate workers trigger no refusal
        best = {k: max(v) for k, v in runs.items()}
        out["security"] = {"jobs": args.jobs, "jobs_per_s": runs, "best": best,
                           "cost_pct": round(100 * (1 - best["secure"] / best["plain"]), 1)}
    if args.only in (None, "assets"):
        out["assets"] = run_child("assets")
    if args.only in (None, "load"):
        out["load"] = run_child("load", str(args.load_jobs), str(args.load_workers))
    if args.only in (None, "render-load"):  # the same with real simulate + render jobs (2 per scene)
        out["render_load"] = run_child("load", str(args.render_jobs), str(args.load_workers), "real")
    if args.only in (None, "store-reads"):
        out["store_reads"] = run_child("store-reads", str(args.store_scenes), "200")
    if args.only in (None, "churn"):
        out["churn"] = run_child("churn", str(args.churn_waves), str(args.churn_workers), str(args.churn_wave_s))
    if args.only in (None, "inspect"):
        out["inspect"] = run_child("inspect", str(args.inspect_views))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
