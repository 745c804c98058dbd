"""The `factory` command line."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from rich.console import Console

from factory.errors import FactoryError

console = Console(stderr=True)


def _cmd_preview(args: argparse.Namespace) -> int:
    from factory.experiments.preview import preview
    from factory.scene.load import load_config

    cfg = load_config(args.config)
    with console.status(f"simulating and rendering scene {args.scene} of {cfg.name}"):
        info = preview(cfg, Path(args.out), args.scene)
    console.print(f"[green]wrote[/] {args.out}: {info['objects']} objects, {info['views']} views ({info['renderer']})")
    print(json.dumps(info))
    return 0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _coordinator_from_args(args: argparse.Namespace, listen: list[str]):  # type: ignore[no-untyped-def]
    from factory.coordinator import Coordinator
    from factory.scene.load import load_config

    if getattr(args, "resume", None):  # the configuration and pipeline stored with the run
        from factory.pipelines.registry import stored_pipeline

        folder = Path(args.resume).resolve()
        cfg, pipe, serve = stored_pipeline(folder)
        return cfg, Coordinator(cfg, folder.parent, listen=listen, lease_s=args.lease_s, max_attempts=args.max_attempts,
                                zenoh_config=getattr(args, "zenoh_config", None), pipeline=pipe, serve_runs=serve,
                                refusals_file=getattr(args, "refusals_file", None))
    if not args.config:
        raise FactoryError("--config is required (or --resume RUN_FOLDER to continue a run as it was started)")

    overrides = {"num_scenes": args.scenes} if getattr(args, "scenes", None) else None
    cfg = load_config(args.config, overrides=overrides)  # validates meshes before any job exists
    train_json = None
    if getattr(args, "train_steps", 0):
        from dataclasses import asdict

        from factory.backends.detector.engine import TrainConfig

        tc = TrainConfig(steps=args.train_steps, min_size=min(480, cfg.intrinsics.height), max_size=max(cfg.intrinsics.width, cfg.intrinsics.height),
                         checkpoint_every=args.train_steps, seed=cfg.seed)
        train_json = json.dumps(asdict(tc))
    from factory.pipelines.generate import make_pipeline

    if args.pipeline == "self-learn":
        from dataclasses import asdict, replace

        from factory.backends.detector.engine import TrainConfig
        from factory.pipelines.selflearn import SelfLearnPipeline, SelfLearnSpec

        if not (args.captures and args.holdout):
            raise FactoryError("--pipeline self-learn needs --captures RUN (training captures) and --holdout RUN (held-out split)")
        tc = TrainConfig(steps=args.train_steps or 200, min_size=min(480, cfg.intrinsics.height),
                         max_size=max(cfg.intrinsics.width, cfg.intrinsics.height), checkpoint_every=args.train_steps or 200, seed=cfg.seed)
        cfg = replace(cfg, name=f"{cfg.name}-self-learn", lighting=replace(cfg.lighting, enabled=True))
        pipe = SelfLearnPipeline(cfg, json.dumps(asdict(tc)), SelfLearnSpec(_run_folder(args.captures), _run_folder(args.holdout),
                                                                             args.rounds, _register_params(args)))
        return cfg, Coordinator(cfg, Path(args.out), listen=listen, lease_s=args.lease_s, max_attempts=args.max_attempts,
                                zenoh_config=getattr(args, "zenoh_config", None), pipeline=pipe, serve_runs=pipe.serve_runs,
                                refusals_file=getattr(args, "refusals_file", None))
    cfg, pipe = make_pipeline(cfg, args.pipeline, reference_run=args.reference, train_args_json=train_json)
    return cfg, Coordinator(cfg, Path(args.out), listen=listen, lease_s=args.lease_s, max_attempts=args.max_attempts,
                            zenoh_config=getattr(args, "zenoh_config", None), pipeline=pipe,
                            refusals_file=getattr(args, "refusals_file", None))


def _register_params(args: argparse.Namespace) -> dict:
    """Register parameters from --method, --param KEY=VALUE and --background."""
    params: dict = {"method": args.method}
    for kv in args.param:
        key, eq, value = kv.partition("=")
        if not eq:
            raise FactoryError(f"--param {kv!r}: expected KEY=VALUE")
        try:
            params[key] = json.loads(value)
        except json.JSONDecodeError:
            params[key] = value
    if args.background:
        params["background_cloud"] = str(Path(args.background).resolve())
    return params


def _progress(coord, workers=None) -> None:  # type: ignore[no-untyped-def]
    """Live progress per stage until the run is done (or every worker has died)."""
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description:>9}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[extra]}"),
                  TimeElapsedColumn(), console=console, transient=False) as progress:
        tasks = {k: progress.add_task(k, total=coord.pipeline.total(k), extra="") for k in coord.pipeline.kinds}
        while True:
            st = coord.status()
            if st["stopped"]:
                raise FactoryError(f"coordinator of run {coord.run} stopped: {st['stopped']}")
            for kind, task in tasks.items():
                c = st["counts"].get(kind, {})
                extra = f"leased {c.get('leased', 0)} failed {c.get('failed', 0)}"
                if kind == "render":
                    extra += f"  {st['images']} images  {st['images_per_s']:.1f}/s"
                progress.update(task, completed=c.get("done", 0) + c.get("failed", 0), extra=extra)
            if st["done"]:
                break
            if workers is not None and all(w.poll() is not None for w in workers):
                raise RuntimeError("every worker process exited before the run was done")
            time.sleep(0.2)


def _summary(coord, elapsed_s: float) -> dict:  # type: ignore[no-untyped-def]
    from factory.store.dataset import summarize

    st = coord.status()
    summ = summarize(coord.folder)
    out = {
        "run": coord.run, "folder": str(coord.folder), "scenes": summ["scenes_rendered"], "images": summ["images"],
        "labels": sum(summ["instances_per_class"].values()), "failures": st["failed"],
        "dropped_objects": summ["dropped_objects"], "elapsed_s": round(elapsed_s, 2),
        "images_per_s": round(summ["images"] / elapsed_s, 2) if elapsed_s > 0 else 0.0, "rejected": st["rejected"],
        "refused": st["refused"], "assets": st["assets"], "cancelled": st["cancelled"],
        "objects": summ["settled_objects"], "solved_cameras": summ["solved_cameras"],
        "reference_matches": summ["reference_matches"], "visib_fract_histogram": summ["visib_fract_histogram"],
        "mean_visib_fract": round(summ["mean_visib_fract"], 3), "settle_steps": summ["settle_steps"],
    }
    from rich.table import Table

    t = Table(title=f"run {coord.run}")
    for k in ("scenes", "images", "labels", "failures", "elapsed_s", "images_per_s"):
        t.add_row(k, str(out[k]))
    console.print(t)
    if st["cancelled"]:
        console.print(f"[red]run {coord.run} was {st['cancelled']}[/]")
    for f in st["failures"][:10]:
        console.print(f"[red]failed[/] {f['job_id']} after {f['attempts']} attempts: {f['error'].strip().splitlines()[-1] if f['error'] else ''}")
    if st["failed"] > 10:
        console.print(f"[red]... {st['failed'] - 10} more failed jobs[/] (factory inspect {coord.folder})")
    return out


def serve_locally(coord, n_workers: int, endpoint: str, worker_args: list[str] = ()) -> dict:  # type: ignore[no-untyped-def]
    """Run a coordinator until its run is done, with `n_workers` local worker processes (0: only
    workers that connect from elsewhere; `worker_args`: e.g. their --zenoh-config); the run's summary."""
    import subprocess
    import time

    workers = []
    t0 = time.time()
    with coord:
        cmd = [sys.executable, "-m", "factory.cli", "worker", "--connect", endpoint, "--kinds", ",".join(coord.pipeline.kinds),
               "--exit-when-done", "--run", coord.run, *worker_args]
        for i in range(n_workers):
            workers.append(subprocess.Popen(cmd + ["--id", f"local-{coord.run}-{i}"], stdin=subprocess.DEVNULL))
        try:
            _progress(coord, workers or None)
        finally:
            for w in workers:
                if w.poll() is None:
                    w.terminate()
            for w in workers:
                try:
                    w.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    w.kill()
        return _summary(coord, time.time() - t0)


def _cmd_up(args: argparse.Namespace) -> int:
    endpoint = f"tcp/127.0.0.1:{args.port or _free_port()}"
    cfg, coord = _coordinator_from_args(args, [endpoint])
    console.print(f"coordinator for run [bold]{coord.run}[/] on {endpoint} (factory status --connect {endpoint}); data in {coord.folder}")
    out = serve_locally(coord, args.workers, endpoint)
    if args.pipeline == "self-learn":
        from factory.pipelines.selflearn import round_report, write_round_report

        report = round_report(coord.folder, coord.pipeline.spec, coord.cfg.class_names)
        files = write_round_report(report, coord.folder)
        console.print((coord.folder / "selflearn.md").read_text())
        out["self_learn"] = {"rounds": report["rounds"], "files": [str(f) for f in files]}
    print(json.dumps(out))
    return 0 if out["failures"] == 0 else 1


def _secure_coordinator(args: argparse.Namespace) -> None:
    """--secure DIR: the zenoh config (TLS, credentials, ACL) from DIR, refusals counted; any
    coordinator: no endpoint reachable from other hosts without them unless --insecure."""
    import tempfile

    import zenoh

    from factory.queue.security import check_exposure, config_getter, router_config

    if not args.listen:
        raise FactoryError("--listen ENDPOINT is required (e.g. tls/0.0.0.0:7447 with --secure DIR)")
    if args.secure:
        if args.zenoh_config:
            raise FactoryError("--secure DIR makes the zenoh config; do not also give --zenoh-config")
        private = Path(tempfile.mkdtemp(prefix="physim-secure-"))
        conf = router_config(Path(args.secure), mtls=args.mtls)
        (private / "coordinator.json5").write_text(json.dumps(conf))
        args.zenoh_config = str(private / "coordinator.json5")
        args.refusals_file = private / "refusals.json"
    zconf = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else None
    check_exposure(args.listen, config_getter(zconf), insecure=args.insecure)
    if args.secure:
        from factory.queue.refusals import start_counting

        start_counting(args.refusals_file)


def _cmd_certs(args: argparse.Namespace) -> int:
    from factory.queue.security import make_certs, parse_users

    users = parse_users(args.user) if args.user else None
    info = make_certs(Path(args.folder), args.host, users, days=args.days, mtls=args.mtls)
    console.print(f"[green]wrote[/] {args.folder}: CA, coordinator certificate for {', '.join(info['hosts'])}, "
                  f"users {', '.join(f'{u} ({chr(43).join(r)})' for u, r in info['users'].items())}")
    console.print(f"  coordinator: factory coordinator --secure {args.folder} --listen tls/0.0.0.0:7447 ...")
    console.print(f"  worker:      factory worker --connect tls/HOST:7447 --zenoh-config {args.folder}/clients/worker.json5")
    console.print(f"  keep {args.folder}/ca.key off every host; give each host only its clients/<user>.json5 and ca.crt")
    print(json.dumps(info))
    return 0


def _cmd_coordinator(args: argparse.Namespace) -> int:
    import time

    if args.connect and args.secure:  # --connect submits the run to a fleet: a peer of its router
        raise FactoryError("--secure DIR makes this coordinator the fleet's TLS router; to join one, give --connect "
                           "with --zenoh-config (e.g. clients/admin.json5 of `factory certs`)")
    if args.listen or not args.connect:
        _secure_coordinator(args)
    cfg, coord = _coordinator_from_args(args, args.listen or [])
    if args.connect:
        coord.mode, coord.connect = "peer", [args.connect]
    where = f"joined the router at {args.connect}" if args.connect else f"listening on {', '.join(args.listen)}"
    t0 = time.time()
    with coord:
        console.print(f"coordinator for run [bold]{coord.run}[/] {where}; data in {coord.folder}")
        _progress(coord)
        out = _summary(coord, time.time() - t0)
        coord.linger()  # workers still connected hear that the run is done before we go
        while args.keep_serving:
            time.sleep(1)
    print(json.dumps(out))
    return 0 if out["failures"] == 0 else 1


def _cmd_worker(args: argparse.Namespace) -> int:
    import multiprocessing as mp

    from factory.queue.worker import Worker

    handlers = dict(h.split("=", 1) for h in args.handler)
    kinds = [k for k in args.kinds.split(",") if k]
    if args.n > 1:
        import signal

        procs = []
        for i in range(args.n):
            a = argparse.Namespace(**{**vars(args), "n": 1, "id": f"{args.id}-{i}" if args.id else None})
            p = mp.get_context("spawn").Process(target=_cmd_worker, args=(a,))
            p.start()
            procs.append(p)

        forwarded: set[int] = set()

        def forward(signum: int, frame: object) -> None:  # each worker finishes its current job, then exits
            forwarded.add(signum)
            for p in procs:
                if p.is_alive() and p.pid is not None:
                    os.kill(p.pid, signum)
        signal.signal(signal.SIGTERM, forward)
        signal.signal(signal.SIGINT, forward)
        for p in procs:
            p.join()
        # (one still starting up when the signal came ends by it: that is the stop asked for)
        failed = [p.exitcode for p in procs if p.exitcode and -p.exitcode not in forwarded]
        if failed:
            console.print(f"[red]{len(failed)} of {len(procs)} worker processes failed[/] (exit codes {failed})")
        return 1 if failed else 0
    w = Worker(args.connect, kinds, run=args.run, worker_id=args.id, handlers=handlers, exit_when_done=args.exit_when_done,
               zenoh_config=args.zenoh_config, batch_max=args.batch_max)
    w.install_signal_handlers()
    return w.serve()


def _client_session(connect: str, zenoh_config: str | None):  # type: ignore[no-untyped-def]
    """A zenoh client session to a coordinator, or a clear error when none can be opened."""
    import zenoh

    from factory.queue.session import make_config

    try:
        return zenoh.open(make_config(mode="client", connect=[connect], config_file=zenoh_config))
    except zenoh.ZError as exc:
        raise FactoryError(f"cannot reach a coordinator at {connect}: {str(exc).splitlines()[0][:300]}") from exc


def _cmd_status(args: argparse.Namespace) -> int:
    import zenoh
    from rich.table import Table

    from factory.queue import keys
    from factory.queue.session import payload_bytes

    with _client_session(args.connect, args.zenoh_config) as s:
        replies = [json.loads(payload_bytes(r.ok)) for r in s.get(keys.status(args.run), timeout=5.0, target=zenoh.QueryTarget.ALL,
                                                                 consolidation=zenoh.ConsolidationMode.NONE) if r.ok is not None]
    if not replies:
        console.print(f"[red]no coordinator answered at {args.connect}[/]")
        return 1
    for st in replies:
        t = Table(title=f"run {st['run']}: {len(st['workers'])} live workers, {st['images']} images, {st['images_per_s']:.2f} images/s")
        for col in ("kind", "queued", "leased", "done", "failed"):
            t.add_column(col)
        for kind, c in sorted(st["counts"].items()):
            t.add_row(kind, *(str(c.get(s, 0)) for s in ("queued", "leased", "done", "failed")))
        console.print(t)
        if st.get("cancelled"):
            console.print(f"[red]run {st['run']} was {st['cancelled']}[/]")
        for f in st["failures"][:10]:
            console.print(f"[red]failed[/] {f['job_id']} ({f['attempts']} attempts): {f['error'].strip().splitlines()[0] if f['error'] else ''}")
        if st.get("failed", 0) > 10:
            console.print(f"[red]... {st['failed'] - 10} more failed jobs[/] (`factory inspect` on the run folder lists them)")
        if st["rejected"]:
            console.print(f"rejected messages: {st['rejected']}")
        if st.get("refused"):
            console.print(f"[yellow]refused by the transport[/] (authentication, TLS, access control): {st['refused']}")
        for kind in st.get("unserved_kinds", []):
            console.print(f"[yellow]waiting:[/] {kind} jobs are queued and no live worker serves {kind} "
                          f"(start one: factory worker --connect ... --kinds {kind})")
    if args.json:
        print(json.dumps(replies))
    return 0


def _cmd_cancel(args: argparse.Namespace) -> int:
    import getpass

    from factory.queue import keys
    from factory.queue.session import payload_bytes

    req = json.dumps({"run": args.run, "reason": args.reason, "by": getpass.getuser()}).encode()
    with _client_session(args.connect, args.zenoh_config) as s:
        replies = list(s.get(keys.admin(args.run, "cancel"), payload=req, timeout=10.0))
    answers = [json.loads(payload_bytes(r.ok)) for r in replies if r.ok is not None]
    errors = [payload_bytes(r.err).decode(errors="replace") for r in replies if r.err is not None]
    if not answers:
        why = f": {'; '.join(errors)}" if errors else " (none there, or this user may not: cancelling needs the admin role)"
        console.print(f"[red]no coordinator of run {args.run} at {args.connect} cancelled it[/]{why}")
        return 1
    for a in answers:
        if a["already"]:
            console.print(f"run [bold]{a['run']}[/]: nothing to cancel ({a['reason']})")
        else:
            console.print(f"run [bold]{a['run']}[/] {a['reason']}: {a['cancelled']} unfinished jobs failed")
    print(json.dumps(answers))
    return 0


def _run_folder(path: str) -> Path:
    from factory.store.layout import shards

    p = Path(path)
    if shards(p):
        return p
    subs = [d for d in sorted(p.iterdir()) if d.is_dir() and shards(d)] if p.is_dir() else []
    if len(subs) == 1:
        return subs[0]
    raise FactoryError(f"{p}: no MCAP shards here" + (f"; runs inside: {', '.join(d.name for d in subs)}" if subs else ""))


def _cmd_inspect(args: argparse.Namespace) -> int:
    from rich.table import Table

    from factory.store.dataset import summarize

    summ = summarize(_run_folder(args.dir))
    t = Table(title=f"{summ['folder']}: {len(summ['shards'])} shards")
    t.add_column("channel")
    t.add_column("schema")
    t.add_column("messages", justify="right")
    for topic, info in summ["channels"].items():
        t.add_row(topic, info["schema"], str(info["messages"]))
    console.print(t)
    console.print(f"scenes settled {summ['scenes_settled']}, rendered {summ['scenes_rendered']}, images {summ['images']}, "
                  f"mean visible fraction {summ['mean_visib_fract']:.2f}, low-visibility labels {summ['low_visibility_labels']}")
    console.print(f"images per class: {summ['images_per_class']}")
    st = summ["settle_steps"]
    if st["scenes"]:
        console.print(f"physics steps per scene: median {st['median']:.0f}, p90 {st['p90']:.0f}, max {st['max']}; "
                      f"{st['at_bound_unsettled']} of {st['scenes']} piles ended at the step bound unsettled; "
                      f"dropped objects {summ['dropped_objects'] or 'none'}")
    for f in summ["failed_jobs"]:
        console.print(f"[red]failed[/] {f['job_id']} after {f['attempts']} attempts: {(f['error'] or '').strip()}")
    if args.json:
        print(json.dumps(summ))
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from factory.sheet import DrawBox, color_for, contact_sheet, draw_boxes, write_png
    from factory.store.dataset import read_views
    from factory.store.messages import decode_rgb

    views = read_views(_run_folder(args.dir), args.scene)
    if not views:
        raise FactoryError(f"{args.dir}: no rendered views for scene {args.scene}")
    images, titles = [], []
    for (scene, v), view in sorted(views.items()):
        boxes = [DrawBox((o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2), o.class_name,
                         color_for(o.class_id), o.low_visibility) for o in view.labels.objects if o.px_count_visib > 0]
        images.append(draw_boxes(decode_rgb(view.rgb_png), boxes))
        titles.append(f"scene {scene} view {v}")
    write_png(args.out, contact_sheet(images, titles))
    console.print(f"[green]wrote[/] {args.out} ({len(images)} views)")
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from factory.experiments.importers import import_apc, import_bop

    src = Path(args.dir)
    if args.format == "bop":
        scene_dir = src / "test" / args.scene if (src / "test" / args.scene).is_dir() else src / args.scene if args.scene else src
        if not (scene_dir / "scene_gt.json").is_file():
            raise FactoryError(f"{scene_dir}: not a BOP scene folder (no scene_gt.json); give the dataset root and --scene")
        rep = import_bop(scene_dir, Path(args.out))
    else:
        rep = import_apc(src, Path(args.out))
    console.print(f"[green]imported[/] {rep.views} views of {rep.scenes} scenes, {rep.objects} labels, classes {rep.class_names} -> {rep.folder}")
    print(json.dumps({"folder": str(rep.folder), "scenes": rep.scenes, "views": rep.views, "objects": rep.objects,
                      "class_names": rep.class_names}))
    return 0


def _progress_bar(total: int, label: str):  # type: ignore[no-untyped-def]
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[extra]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console)


def _sources(paths: list[str], connect: str | None, zenoh_config: str | None = None):  # type: ignore[no-untyped-def]
    """Runs by folder, or by name from a coordinator's store API (--connect)."""
    from factory.backends.detector.data import LocalRun, RemoteRun

    if connect:
        import zenoh

        from factory.queue.session import make_config

        session = zenoh.open(make_config(mode="client", connect=[connect], config_file=zenoh_config))
        return [RemoteRun(session, p) for p in paths]
    return [LocalRun(_run_folder(p)) for p in paths]


def _cmd_train(args: argparse.Namespace) -> int:
    from factory.backends.detector.engine import TrainConfig, train

    cfg = TrainConfig(arch=args.arch, pretrained=args.pretrained, steps=args.steps, batch=args.batch, lr=args.lr,
                      backbone_lr=args.backbone_lr, min_size=args.min_size, max_size=args.max_size, seed=args.seed,
                      checkpoint_every=args.checkpoint_every, backbone_weights=args.backbone_weights,
                      loader_workers=args.loader_workers, white_balance=args.white_balance)
    with _progress_bar(args.steps, "train") as bar:
        task = bar.add_task("train", total=args.steps, extra="")

        def show(step: int, total: int, loss: float, terms: dict, ips: float) -> None:
            bar.update(task, completed=step, extra=f"loss {loss:.3f}  {ips:.1f} img/s")

        res = train(cfg, _sources(args.data, args.connect, args.zenoh_config), Path(args.out), progress=show)
    console.print(f"[green]trained[/] {res['steps']} steps on {res['images']} images ({res['device']}, "
                  f"{res['images_per_s']:.2f} images/s); final loss {res['final_loss']:.3f}")
    print(json.dumps(res))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from factory.backends.detector.engine import evaluate, load_model

    model, classes, _ = load_model(Path(args.model))
    (source,) = _sources([args.on], args.connect, args.zenoh_config)
    report = evaluate(model, classes, source, score_threshold=args.score_threshold, out_dir=Path(args.out), tta=args.tta)
    console.print(f"success rate {report['success_rate']:.3f} (IoU > 0.5, score >= {args.score_threshold}), "
                  f"AP {report['AP']:.3f}, AP50 {report['AP50']:.3f} on {report['objects']} objects; "
                  f"{report['ms_per_image']:.0f} ms/image ({report['device']}); wrote {args.out}")
    print(json.dumps(report))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from factory.experiments.export import export_coco

    res = export_coco(_run_folder(args.run), Path(args.out))
    console.print(f"[green]exported[/] {res['images']} images, {res['annotations']} annotations -> {res['path']}")
    print(json.dumps(res))
    return 0


def _cmd_table3(args: argparse.Namespace, cfg, real: Path) -> int:  # type: ignore[no-untyped-def]
    import numpy as np

    from factory.experiments.table3 import bop_symmetries, captures_from_run, detector_source, run_table3
    from factory.geometry.registration import METHODS, params_from_json

    captures = [c for c in captures_from_run(cfg, real) if any(np.frombuffer(v.depth_mm, "<u2").any() for v in c.views)]
    if not captures:
        raise FactoryError(f"{real}: no scene with depth and 6D ground-truth poses of {cfg.name}'s classes")
    methods = tuple(m for m in args.methods.split(",") if m) if args.methods != DEFAULT_TABLE1_METHODS else METHODS
    try:
        params = params_from_json(json.dumps(_register_params(argparse.Namespace(method=methods[0], param=args.param,
                                                                                 background=args.background))))
    except ValueError as exc:
        raise FactoryError(f"register params: {exc}") from exc
    detector = None
    if args.model:
        from factory.backends.detector.engine import load_model

        model, classes, _ = load_model(_run_folder(args.model))
        detector = detector_source(model, classes, params.score_threshold)
    sym = None
    if args.symmetries:
        from factory.experiments.importers import LM_NAMES

        sym = bop_symmetries(Path(args.symmetries), LM_NAMES)
    report = run_table3(captures, methods, params, Path(args.out), detector_boxes=detector, symmetries=sym)
    console.print((Path(args.out) / "table3.md").read_text())
    print(json.dumps(report["rows"]))
    return 0


DEFAULT_TABLE1_METHODS = "physics,uniform,physics_light,test_distribution"


def _cmd_experiment(args: argparse.Namespace) -> int:
    from factory.coordinator import Coordinator
    from factory.experiments.table1 import BUDGETS, run_table1
    from factory.scene.load import load_config

    cfg = load_config(args.config)
    real = Path(args.real)
    if not (real.is_dir() and any(real.glob("shard-*.mcap"))):
        raise FactoryError(f"{real}: not an imported run; create one with `factory import bop ... --out {real}`")
    if args.name == "table3":
        return _cmd_table3(args, cfg, real)
    from dataclasses import replace

    budget = BUDGETS[args.budget].for_views(len(cfg.cameras))  # equal images whatever the rig (APC: 15 views)
    budget = replace(budget, scenes=args.scenes or budget.scenes, steps=args.steps or budget.steps)
    if args.workers == 0 and not args.listen:
        raise FactoryError("--workers 0 needs --listen ENDPOINT for workers on other machines to connect to")
    if args.listen or args.secure:  # an endpoint other hosts reach: TLS, credentials and ACL (or --insecure)
        _secure_coordinator(args)
    listen = args.listen or [f"tcp/127.0.0.1:{_free_port()}"]
    worker_args = _local_worker_args(args)

    def generate(gcfg, pipe, data: Path) -> dict:  # type: ignore[no-untyped-def]
        """Each training set is a run of the factory: a coordinator, local and remote workers."""
        coord = Coordinator(gcfg, data, listen=listen, pipeline=pipe, zenoh_config=args.zenoh_config,
                            refusals_file=getattr(args, "refusals_file", None))
        summary = serve_locally(coord, args.workers, listen[0].replace("0.0.0.0", "127.0.0.1"), worker_args)
        if summary["failures"]:
            raise FactoryError(f"run {gcfg.name}: {summary['failures']} jobs failed; see `factory inspect {data / gcfg.name}`")
        return summary

    methods = tuple(m for m in args.methods.split(",") if m)
    report = run_table1(cfg, real, Path(args.out), budget, generate, score_threshold=args.score_threshold,
                        arch=args.arch, pretrained=args.pretrained, methods=methods, white_balance=args.white_balance,
                        reference_run=Path(args.reference) if args.reference else None, tta=args.tta,
                        evaluate_only=args.evaluate_only,
                        progress=lambda m: console.print(f"[bold]table1[/]: {m}"))
    console.print((Path(args.out) / "table1.md").read_text())
    print(json.dumps(report))
    return 0


def _cmd_label(args: argparse.Namespace) -> int:
    from factory.coordinator import Coordinator
    from factory.pipelines.label import LabelPipeline, LabelSpec, label_config, label_report, label_sheet_png
    from factory.scene.load import load_config
    from factory.store.reader import read_metadata

    capture = _run_folder(args.on)
    out = Path(args.out)
    if out.resolve() == capture.resolve():
        raise FactoryError(f"--out {out} is the capture itself; choose another folder")
    boxes, _, model = args.boxes.partition(":")
    model_run = _run_folder(model) if model else None
    params = _register_params(args)
    if args.background:
        T_bin = read_metadata(capture).get("physim.run", {}).get("T_world_bin")
        if T_bin and "background_T_world" not in params:
            params["background_T_world"] = json.loads(T_bin)  # APC bin scans live in the bin's frame
    cfg = label_config(load_config(args.config), capture, out.name)
    pipe = LabelPipeline(cfg, LabelSpec(capture, boxes, model_run, params))
    serve = {capture.name: capture, **({model_run.name: model_run} if model_run else {})}
    if args.connect:  # a peer of an existing router: its workers (on any host) serve the jobs
        coord = Coordinator(cfg, out.parent, listen=args.listen or [], mode="peer", connect=[args.connect], pipeline=pipe,
                            serve_runs=serve, lease_s=args.lease_s, zenoh_config=args.zenoh_config)
        summary = serve_locally(coord, args.workers, args.connect)
    else:
        if args.listen or args.secure:  # an endpoint other hosts reach: TLS, credentials and ACL (or --insecure)
            _secure_coordinator(args)
        listen = args.listen or [f"tcp/127.0.0.1:{_free_port()}"]
        coord = Coordinator(cfg, out.parent, listen=listen, pipeline=pipe, serve_runs=serve, lease_s=args.lease_s,
                            zenoh_config=args.zenoh_config, refusals_file=getattr(args, "refusals_file", None))
        summary = serve_locally(coord, args.workers, listen[0].replace("0.0.0.0", "127.0.0.1"), _local_worker_args(args))
    report = label_report(capture, out, cfg.class_names)
    (out / "label_report.json").write_text(json.dumps(report, indent=2))
    sheet = label_sheet_png(capture, out, out / "labels.png")
    from rich.table import Table

    t = Table(title=f"{out.name}: {boxes} boxes, {args.method}")
    for col in ("scene", "object", "verdict", "lcp", "rmse mm", "box IoU", "depth viol.", "views", "points", "s"):
        t.add_column(col)
    for o in report["objects"]:
        t.add_row(str(o["scene"]), o["class"], "[green]accepted[/]" if o["accepted"] else f"[red]{o['reason']}[/]", f"{o['lcp']:.2f}",
                  f"{o['rmse_mm']:.1f}", f"{o['box_agreement']:.2f}", f"{o['depth_violation']:.2f}", str(o["views_with_box"]),
                  str(o["cloud_points"]), f"{o['seconds']:.2f}")
    console.print(t)
    if report["pairs"]:
        console.print(f"projected visible boxes vs the capture's boxes: IoU > 0.5 in {report['iou_over_0.5']}/{report['pairs']} "
                      f"(object, view) pairs ({report['share']:.0%}); {report['false_labels']} labels of objects the capture does not show")
    console.print(f"wrote {out} and {sheet}")
    print(json.dumps({"summary": summary, **{k: v for k, v in report.items() if k != "pair_ious"}}))
    return 0 if summary["failures"] == 0 else 1


ARCHS = ("efficientnet_lite0_fpn", "mobilenet_v3_large_fpn", "resnet50_fpn")  # factory.backends.detector.model.ARCHS, without importing torch


def security_opts(p: argparse.ArgumentParser) -> None:
    """--secure/--mtls/--insecure of every command that serves a coordinator on --listen."""
    p.add_argument("--secure", metavar="DIR", help="TLS, credentials and access control by role from DIR (made by `factory certs DIR`)")
    p.add_argument("--mtls", action="store_true", help="with --secure: clients must also present a certificate of the CA")
    p.add_argument("--insecure", action="store_true", help="serve a non-loopback endpoint without TLS, credentials and access control")


def _local_worker_args(args: argparse.Namespace) -> list[str]:
    """What local worker processes need to reach a --secure coordinator: the worker's client config."""
    if not getattr(args, "secure", None):
        return []
    conf = Path(args.secure) / "clients" / "worker.json5"
    if not conf.is_file():
        raise FactoryError(f"{conf}: missing; local workers of a --secure coordinator use the `worker` user of `factory certs`")
    return ["--zenoh-config", str(conf)]


def build_parser() -> argparse.ArgumentParser:
    from factory.pipelines.generate import GENERATORS

    p = argparse.ArgumentParser(prog="factory", description="physim factory: physics-aware synthetic data for perception")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)
    pv = sub.add_parser("preview", help="simulate and render one scene, write a contact sheet")
    pv.add_argument("--config", required=True)
    pv.add_argument("--out", default="preview.png")
    pv.add_argument("--scene", type=int, default=0)
    pv.set_defaults(func=_cmd_preview)

    def run_opts(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--config", help="scene configuration (TOML)")
        sp.add_argument("--out", default="runs", help="data folder; the run goes to OUT/<name>")
        sp.add_argument("--scenes", type=int, help="override num_scenes")
        sp.add_argument("--lease-s", type=float, default=30.0,
                        help="a job whose lease is not renewed for this long is requeued (a dead worker's jobs are requeued at once by liveliness)")
        sp.add_argument("--max-attempts", type=int, default=3)
        sp.add_argument("--train-steps", type=int, default=0, help="then train a detector on the run as a train job")
        sp.add_argument("--pipeline", default="generate", choices=[*GENERATORS, "self-learn"],
                        help="generator: the config as written, or one of Table I's (the run is named <name>-<pipeline>); "
                             "self-learn: synthetic -> train -> label --captures -> retrain, --rounds times")
        sp.add_argument("--captures", help="self-learn: the training captures (an imported real or a reality run)")
        sp.add_argument("--holdout", help="self-learn: the held-out split each round's detector is evaluated on")
        sp.add_argument("--rounds", type=int, default=1, help="self-learn: label-and-retrain rounds")
        sp.add_argument("--method", default="lcp-hypotheses", help="self-learn: registration method")
        sp.add_argument("--param", action="append", default=[], help="self-learn: register parameter KEY=VALUE")
        sp.add_argument("--background", default="", help="self-learn: scan of the empty surface (PLY)")
        sp.add_argument("--reference", help="test_distribution: a real run with 6D poses (e.g. a `factory import bop` run)")

    up = sub.add_parser("up", help="coordinator + N local workers: the embedded default")
    run_opts(up)
    up.add_argument("--workers", type=int, default=2)
    up.add_argument("--port", type=int, default=0, help="loopback port (default: a free one)")
    up.set_defaults(func=_cmd_up)
    co = sub.add_parser("coordinator", help="serve a run to workers on other machines")
    run_opts(co)
    co.add_argument("--listen", action="append", default=None, help="zenoh endpoint, e.g. tcp/0.0.0.0:7447")
    co.add_argument("--keep-serving", action="store_true")
    co.add_argument("--resume", help="continue this run folder with the configuration and pipeline stored in it")
    co.add_argument("--zenoh-config", help="zenoh JSON5 file (see deploy/coordinator.json5)")
    co.add_argument("--connect", help="submit this run to a running fleet: join the zenoh router at this endpoint "
                                      "(a secure one: --zenoh-config with the admin's client config)")
    security_opts(co)
    co.set_defaults(func=_cmd_coordinator)
    ce = sub.add_parser("certs", help="a CA, the coordinator's certificate, users with roles and zenoh configs, for --secure")
    ce.add_argument("folder")
    ce.add_argument("--host", action="append", default=[], help="a name or address workers use to reach the coordinator (repeatable)")
    ce.add_argument("--user", action="append", default=[], metavar="NAME:ROLE[+ROLE]",
                    help="a user and its roles (worker, reader, admin); default: worker, trainer (worker+reader), reader, admin")
    ce.add_argument("--days", type=int, default=365)
    ce.add_argument("--mtls", action="store_true", help="also a client certificate per user (for --mtls coordinators)")
    ce.set_defaults(func=_cmd_certs)
    wk = sub.add_parser("worker", help="a stateless worker")
    wk.add_argument("--connect", action="append", required=True, help="coordinator or router endpoint")
    wk.add_argument("--kinds", default="simulate,render")
    wk.add_argument("-n", type=int, default=1, help="worker processes")
    wk.add_argument("--run", default="*", help="serve only this run")
    wk.add_argument("--id", default=None)
    wk.add_argument("--handler", action="append", default=[], help="KIND=module:function")
    wk.add_argument("--exit-when-done", action="store_true")
    wk.add_argument("--zenoh-config", help="zenoh JSON5 file (see deploy/worker.json5)")
    wk.add_argument("--batch-max", type=int, default=32,
                    help="most jobs claimed and acknowledged at once (jobs under 50 ms are batched; 1: never)")
    wk.set_defaults(func=_cmd_worker)
    stp = sub.add_parser("status", help="per kind: queued, leased, done, failed; workers; images/s")
    stp.add_argument("--connect", default="tcp/127.0.0.1:7447")
    stp.add_argument("--run", default="*")
    stp.add_argument("--json", action="store_true")
    stp.add_argument("--zenoh-config", help="zenoh JSON5 config (TLS, credentials)")
    stp.set_defaults(func=_cmd_status)
    ca = sub.add_parser("cancel", help="cancel a run: its unfinished jobs fail with the reason (admin role)")
    ca.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ca.add_argument("--run", required=True)
    ca.add_argument("--reason", default="", help="recorded with every cancelled job")
    ca.add_argument("--zenoh-config", help="zenoh JSON5 config (TLS, the admin's credentials)")
    ca.set_defaults(func=_cmd_cancel)
    ins = sub.add_parser("inspect", help="channels, counts, classes, label statistics, failures of a run")
    ins.add_argument("dir")
    ins.add_argument("--json", action="store_true", help="then the summary as one JSON line")
    ins.set_defaults(func=_cmd_inspect)
    im = sub.add_parser("import", help="real data into the MCAP layout (source=real)")
    im.add_argument("format", choices=["bop", "apc"])
    im.add_argument("dir")
    im.add_argument("--scene", default="", help="BOP scene id, e.g. 000002")
    im.add_argument("--out", required=True, help="run folder to create")
    im.set_defaults(func=_cmd_import)
    tr = sub.add_parser("train", help="train a Faster R-CNN on one or more runs")
    tr.add_argument("--data", action="append", required=True, help="run folder (or run name with --connect)")
    tr.add_argument("--connect", help="read the runs from a coordinator's store API instead")
    tr.add_argument("--zenoh-config", help="zenoh JSON5 config for --connect (TLS, credentials)")
    tr.add_argument("--out", required=True, help="training run folder (checkpoints are its MCAP attachments); resumes if it exists")
    tr.add_argument("--arch", default="efficientnet_lite0_fpn", choices=list(ARCHS))
    tr.add_argument("--pretrained", default="imagenet", choices=["imagenet", "none"],
                    help="imagenet: weights shipped in a PyPI wheel (efficientnet_lite0_fpn); none: from scratch")
    tr.add_argument("--steps", type=int, default=2000)
    tr.add_argument("--batch", type=int, default=4)
    tr.add_argument("--lr", type=float, default=4e-4, help="heads (FPN, RPN, box head)")
    tr.add_argument("--backbone-lr", type=float, default=1e-4, help="the pretrained backbone body")
    tr.add_argument("--loader-workers", type=int, default=-1, help="DataLoader processes (-1: 0 on CPU, 4 on CUDA)")
    tr.add_argument("--min-size", type=int, default=480)
    tr.add_argument("--max-size", type=int, default=640)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--checkpoint-every", type=int, default=200)
    tr.add_argument("--backbone-weights", help="local file of backbone weights (nothing is downloaded)")
    tr.add_argument("--white-balance", type=float, default=0.0,
                    help="probability of a per-channel colour gain (0.8-1.2) in augmentation")
    tr.set_defaults(func=_cmd_train)
    ev = sub.add_parser("evaluate", help="success rate and COCO AP of a detector on a run")
    ev.add_argument("--model", required=True, help="training run folder or checkpoint .pt")
    ev.add_argument("--on", required=True, help="run folder (or name with --connect)")
    ev.add_argument("--connect")
    ev.add_argument("--zenoh-config", help="zenoh JSON5 config for --connect (TLS, credentials)")
    ev.add_argument("--score-threshold", type=float, default=0.5)
    ev.add_argument("--out", default="eval", help="folder for report.json and detections.png")
    ev.add_argument("--tta", default="flip", choices=["none", "flip"],
                    help="test-time augmentation: flip also detects on the mirrored image and fuses the two (default)")
    ev.set_defaults(func=_cmd_evaluate)
    ex = sub.add_parser("export", help="export a run")
    ex.add_argument("format", choices=["coco"])
    ex.add_argument("run")
    ex.add_argument("out")
    ex.set_defaults(func=_cmd_export)
    xp = sub.add_parser("experiment", help="the paper's Table I (generators) or Table III (pose labelling) comparison")
    xp.add_argument("name", choices=["table1", "table3"])
    xp.add_argument("--config", required=True, help="scene configuration whose classes match the real run (examples/lmo.toml)")
    xp.add_argument("--real", required=True, help="imported real run to evaluate on")
    xp.add_argument("--budget", default="smoke", choices=["smoke", "small", "cpu", "full"])
    xp.add_argument("--workers", type=int, default=2, help="local worker processes per training set (0: remote workers only)")
    xp.add_argument("--listen", action="append", default=None,
                    help="coordinator endpoint for workers on other machines (default: a loopback port)")
    xp.add_argument("--zenoh-config", help="zenoh JSON5 file of the training sets' coordinators (TLS, credentials, ACL)")
    security_opts(xp)
    xp.add_argument("--methods", default=DEFAULT_TABLE1_METHODS,
                    help="table1: generators; table3: registration methods (default: all four)")
    xp.add_argument("--model", help="table3: a training run whose detector gives the second segmentation source")
    xp.add_argument("--symmetries", help="table3: BOP models_info.json (errors modulo the objects' symmetries)")
    xp.add_argument("--param", action="append", default=[], help="table3: register parameter KEY=VALUE")
    xp.add_argument("--background", default="", help="table3: scan of the empty surface (PLY)")
    xp.add_argument("--arch", default=None, choices=list(ARCHS))
    xp.add_argument("--pretrained", default="imagenet", choices=["imagenet", "none"])
    xp.add_argument("--score-threshold", type=float, default=0.5)
    xp.add_argument("--white-balance", type=float, default=0.0, help="table1: white-balance augmentation probability")
    xp.add_argument("--tta", default="flip", choices=["none", "flip"],
                    help="table1: test-time augmentation of the evaluation (flip: the mirrored image too, fused; default)")
    xp.add_argument("--evaluate-only", action="store_true",
                    help="table1: evaluate the detectors of a finished Table I in --out again (e.g. with another --tta); "
                         "its training sets, detectors and their times are kept")
    xp.add_argument("--reference", help="table1: a run whose 6D poses test_distribution aims at (default: --real's own; "
                                        "for a real run without poses, a `factory label` run of it)")
    xp.add_argument("--scenes", type=int, help="override the budget's scenes per training set")
    xp.add_argument("--steps", type=int, help="override the budget's training steps")
    xp.add_argument("--out", default="runs/experiment")
    xp.set_defaults(func=_cmd_experiment)
    lb = sub.add_parser("label", help="label a capture run by pose estimation (register jobs through a coordinator)")
    lb.add_argument("--on", required=True, help="capture run folder (factory import apc|bop, or a reality run)")
    lb.add_argument("--config", required=True, help="configuration naming the object models and the resting surface")
    lb.add_argument("--boxes", default="gt", help="gt (the capture's visible boxes) or model:TRAIN_RUN (a trained detector)")
    lb.add_argument("--method", default="lcp-hypotheses", choices=["pca-icp", "ransac-fpfh-icp", "fgr-icp", "lcp-hypotheses"])
    lb.add_argument("--out", required=True, help="the labelled run's folder")
    lb.add_argument("--background", default="", help="scan of the empty surface (PLY), e.g. ../shared/data/apc/bins/binB.ply")
    lb.add_argument("--param", action="append", default=[], help="register parameter KEY=VALUE (voxel_m, min_lcp, crop, ...)")
    lb.add_argument("--workers", type=int, default=1, help="local register workers (0: remote workers only, with --listen)")
    lb.add_argument("--listen", action="append", default=None, help="coordinator endpoint (default: a loopback port)")
    lb.add_argument("--lease-s", type=float, default=30.0)
    lb.add_argument("--connect", help="join the zenoh router at this endpoint (workers connected to it do the jobs)")
    lb.add_argument("--zenoh-config", help="zenoh JSON5 config (TLS, credentials)")
    security_opts(lb)
    lb.set_defaults(func=_cmd_label)
    sh = sub.add_parser("show", help="one scene's views with boxes drawn, as a PNG")
    sh.add_argument("dir")
    sh.add_argument("--scene", type=int, default=0)
    sh.add_argument("--out", default="sheet.png")
    sh.set_defaults(func=_cmd_show)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if (getattr(args, "listen", "") is None and args.command not in ("label", "experiment")  # those pick a free port
            and not getattr(args, "connect", None)):  # a coordinator joining a router need not listen
        args.listen = ["tcp/127.0.0.1:7447"]
    try:
        return int(args.func(args))
    except FactoryError as exc:
        console.print(f"[red]error:[/] {exc}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
