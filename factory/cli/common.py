"""Helpers the command modules share: the console, coordinators served locally, progress, security options, run folders."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape

from factory.errors import FactoryError

# Off a terminal (a pipe, a log file, CI) nothing is wrapped at 80 columns nor cut to fit: a
# table row or a path stays one line to grep and copy.
console = Console(stderr=True, width=None if sys.stderr.isatty() else 10_000)

ARCHS = ("efficientnet_lite0_fpn", "efficientnet_lite1_fpn", "efficientnet_lite2_fpn", "mobilenet_v3_large_fpn", "resnet50_fpn")  # factory.backends.detector.model.ARCHS, without importing torch
REGISTER_METHODS = ("pca-icp", "ransac-fpfh-icp", "fgr-icp", "lcp-hypotheses")  # factory.geometry.registration.METHODS


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """--help shows each option's default, unless it has none worth saying (None, False, an
    empty list or text) or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if ("default" in text or action.default is None or action.default is False or action.default in ("", [], argparse.SUPPRESS)
                or not action.option_strings):
            return text
        return super()._get_help_string(action) or text


def tidy(value: Any) -> Any:
    """A result as people and JSON parsers want it: floats rounded to 3 decimals (3 significant
    digits below 0.1), NaN and infinities as null (strict JSON, e.g. jq)."""
    if isinstance(value, float):
        if not math.isfinite(value):
            return None
        return value if value == 0 else round(value, max(3, 2 - math.floor(math.log10(abs(value)))))
    if isinstance(value, dict):
        return {k: tidy(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [tidy(v) for v in value]
    return value


def print_json(result: Any, *, rounded: bool = True) -> None:
    """A command's result: one JSON line on stdout, the only thing a command writes there;
    `rounded=False` where it repeats a report file's numbers (evaluate, experiment, label),
    which it must equal (non-finite numbers are null either way: strict JSON)."""
    print(json.dumps(tidy(result) if rounded else _finite(result), allow_nan=False), flush=True)


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def print_table(table: Any) -> None:
    """A rich Table with its title on a line of its own: rich wraps a title to the table's
    width, which cuts a long run folder's path in two."""
    if table.title:
        console.print(f"[bold]{escape(str(table.title))}[/]", soft_wrap=True)
        table.title = None
    console.print(table)


def plural(n: int, word: str, words: str | None = None) -> str:
    """`1 scene`, `2 scenes`."""
    return f"{n} {word if n == 1 else (words or word + 's')}"


def log_level(args: argparse.Namespace) -> int:
    """-q: errors only; default: warnings; -v: info; -vv: debug."""
    if getattr(args, "quiet", False):
        return logging.ERROR
    verbose = getattr(args, "verbose", 0)
    return (logging.WARNING, logging.INFO)[verbose] if verbose < 2 else logging.DEBUG


def verbosity_flags() -> list[str]:
    """The -q/-v flags that give a child process this process's log level."""
    level = logging.getLogger().getEffectiveLevel()
    return ["-q"] if level >= logging.ERROR else [] if level >= logging.WARNING else ["-v"] if level >= logging.INFO else ["-vv"]


def at_least(least: int, hint: str = ""):  # type: ignore[no-untyped-def]
    """An argparse type: a whole number of at least `least` (argparse names the flag and exits 2);
    `hint`, what to do instead, is said after a number below it."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number of at least {least}, got {text!r}") from None
        if value < least:
            raise argparse.ArgumentTypeError(f"must be a whole number of at least {least}, got {value}{hint}")
        return value
    parse.__name__ = f"at least {least}"
    return parse


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def coordinator_from_args(args: argparse.Namespace, listen: list[str]):  # type: ignore[no-untyped-def]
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

        from factory.backends.detector.config import TrainConfig

        tc = TrainConfig(steps=args.train_steps, min_size=min(480, cfg.intrinsics.height), max_size=max(cfg.intrinsics.width, cfg.intrinsics.height),
                         checkpoint_every=args.train_steps, seed=cfg.seed)
        train_json = json.dumps(asdict(tc))
    from factory.pipelines.generate import make_pipeline

    if args.pipeline == "self-learn":
        from dataclasses import asdict, replace

        from factory.backends.detector.config import TrainConfig
        from factory.pipelines.selflearn import SelfLearnPipeline, SelfLearnSpec

        if not (args.captures and args.holdout):
            raise FactoryError("--pipeline self-learn needs --captures RUN (training captures) and --holdout RUN (held-out split)")
        tc = TrainConfig(steps=args.train_steps or 200, min_size=min(480, cfg.intrinsics.height),
                         max_size=max(cfg.intrinsics.width, cfg.intrinsics.height), checkpoint_every=args.train_steps or 200, seed=cfg.seed)
        cfg = replace(cfg, name=f"{cfg.name}-self-learn", lighting=replace(cfg.lighting, enabled=True))
        pipe = SelfLearnPipeline(cfg, json.dumps(asdict(tc)), SelfLearnSpec(run_folder(args.captures), run_folder(args.holdout),
                                                                             args.rounds, register_params(args)))
        return cfg, Coordinator(cfg, Path(args.out), listen=listen, lease_s=args.lease_s, max_attempts=args.max_attempts,
                                zenoh_config=getattr(args, "zenoh_config", None), pipeline=pipe, serve_runs=pipe.serve_runs,
                                refusals_file=getattr(args, "refusals_file", None))
    cfg, pipe = make_pipeline(cfg, args.pipeline, reference_run=args.reference, train_args_json=train_json)
    check_local_backend(pipe, getattr(args, "workers", 0) or 0)
    return cfg, Coordinator(cfg, Path(args.out), listen=listen, lease_s=args.lease_s, max_attempts=args.max_attempts,
                            zenoh_config=getattr(args, "zenoh_config", None), pipeline=pipe,
                            refusals_file=getattr(args, "refusals_file", None))


def register_params(args: argparse.Namespace) -> dict:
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


def progress(coord, workers=None) -> None:  # type: ignore[no-untyped-def]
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


def summary(coord, elapsed_s: float, *, already_complete: bool = False) -> dict:  # type: ignore[no-untyped-def]
    """The run's counts, printed as a table and returned for the JSON result; a run that was
    complete before this command (a rerun) says so instead of timing nothing."""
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
        "already_complete": already_complete,
    }
    if already_complete:
        out["images_per_s"] = None  # nothing was made now
        console.print(f"run [bold]{coord.run}[/] is already complete: {plural(out['scenes'], 'scene')}, "
                      f"{plural(out['images'], 'image')}, {plural(out['labels'], 'label')}, "
                      f"{plural(out['failures'], 'failed job')} in {coord.folder}; nothing to do "
                      "(another --runs folder or run name makes a new run)")
    else:
        from rich.table import Table

        t = Table(title=f"run {coord.run}")
        for k in ("scenes", "images", "labels", "failures", "elapsed_s", "images_per_s"):
            t.add_row(k, str(tidy(out[k])))
        print_table(t)
    if st["cancelled"]:
        console.print(f"[red]run {coord.run} was {st['cancelled']}[/]")
    for scene, reasons in summ["empty_scenes"][:10]:
        warn_no_object(scene, reasons)
    out["empty_scenes"] = [scene for scene, _ in summ["empty_scenes"]]
    for f in st["failures"][:10]:
        console.print(f"[red]failed[/] {f['job_id']} after {f['attempts']} attempts: "
                      f"{escape(f['error'].strip().splitlines()[-1]) if f['error'] else ''}")
    if st["failed"] > 10:
        console.print(f"[red]... {st['failed'] - 10} more failed jobs[/] (factory inspect {coord.folder})")
    return out


def warn_no_object(scene: int, reasons: dict[str, int]) -> None:
    """A settled scene with no object left (all fell off, found no room, ...): said on stderr,
    not left to a silent `0 objects`; the usual cause is a scale that makes the objects huge."""
    why = ", ".join(f"{r} {n}" for r, n in sorted(reasons.items()))
    console.print(f"[yellow]warning:[/] scene {scene} keeps no object: {sum(reasons.values())} dropped ({escape(why)}); "
                  "check each object's scale (a mesh file's converts its units to metres; on a built-in object it "
                  "replaces the built-in's own, e.g. duck 0.05) and the surface size", soft_wrap=True)


def summary_if_complete(coord) -> dict | None:  # type: ignore[no-untyped-def]
    """A rerun of a finished run has nothing to serve: its summary (said to be complete), the
    coordinator closed unstarted; None for a run with work left."""
    if not coord.is_done():
        return None
    try:
        return summary(coord, 0.0, already_complete=True)
    finally:
        coord.close()


def cores_each(processes: int) -> int:
    """The host's cores shared among `processes` worker processes, at least one each: the
    threads a job of each may use (factory worker --threads)."""
    return max(1, (os.cpu_count() or 1) // max(1, processes))


def serve_locally(coord, n_workers: int, endpoint: str, worker_args: list[str] = ()) -> dict:  # type: ignore[no-untyped-def]
    """Run a coordinator until its run is done, with `n_workers` local worker processes (0: only
    workers that connect from elsewhere; `worker_args`: e.g. their --zenoh-config); the run's summary."""
    import subprocess
    import time

    workers = []
    t0 = time.time()
    done = summary_if_complete(coord)
    if done is not None:
        return done
    with coord:
        cmd = [sys.executable, "-m", "factory.cli", *verbosity_flags(), "worker", "--connect", endpoint,
               "--kinds", ",".join(coord.pipeline.kinds), "--exit-when-done", "--run", coord.run,
               "--threads", str(cores_each(n_workers)), *worker_args]
        for i in range(n_workers):
            workers.append(subprocess.Popen(cmd + ["--id", f"local-{coord.run}-{i}"], stdin=subprocess.DEVNULL))
        try:
            progress(coord, workers or None)
        finally:
            for w in workers:
                if w.poll() is None:
                    w.terminate()
            for w in workers:
                try:
                    w.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    w.kill()
        return summary(coord, time.time() - t0)


def check_local_backend(pipeline, n_workers: int) -> None:  # type: ignore[no-untyped-def]
    """Local workers that could not draw the run's render jobs would wait for ever: say why
    before the run's folder and jobs are made."""
    from factory.coordinator.common import needed_backend

    need = needed_backend(pipeline, "render")
    if need == "cycles" and n_workers > 0:
        from factory.backends.blender import cycles_unavailable

        why = cycles_unavailable()
        if why is not None:
            raise FactoryError(f"{pipeline.cfg.source}: render.backend = \"cycles\", and no local worker can render with cycles: {why}")


def check_listen(args: argparse.Namespace) -> None:
    """What every command that serves a coordinator checks before anything is made: an
    endpoint it listens on (--listen) is reachable from other hosts only with TLS, credentials
    and the ACL (--secure DIR, or a --zenoh-config that sets them) unless --insecure; one that
    joins a router (--connect) is not the fleet's TLS router, so --secure is refused there."""
    if getattr(args, "connect", None) and args.secure:
        raise FactoryError("--secure DIR makes this coordinator the fleet's TLS router; to join one, give --connect "
                           "with --zenoh-config (e.g. clients/admin.json5 of `factory certs`)")
    if args.listen or args.secure:
        secure_coordinator(args)
    check_free(args.listen or [])  # (after the exposure check: an exposed endpoint is refused as such)


def check_free(endpoints: Sequence[str]) -> None:
    """Each tcp/tls (udp/quic) endpoint's address can be bound here, before anything is made:
    a taken port is one line, not zenoh's traceback after a run folder and its job table exist.
    SO_REUSEADDR as zenoh binds: a port held only by connections closing (TIME_WAIT) is free."""
    import socket

    for endpoint in endpoints:
        proto, _, addr = endpoint.partition("/")
        kind = {"tcp": socket.SOCK_STREAM, "tls": socket.SOCK_STREAM, "udp": socket.SOCK_DGRAM, "quic": socket.SOCK_DGRAM}.get(proto)
        host, _, port = addr.split("?")[0].split("#")[0].rpartition(":")
        if kind is None or not port.isdigit() or int(port) == 0:
            continue
        try:
            infos = socket.getaddrinfo(host.strip("[]") or None, int(port), type=kind, flags=socket.AI_PASSIVE)
        except socket.gaierror as exc:
            raise FactoryError(f"--listen {endpoint}: cannot resolve {host!r}: {exc.strerror}") from exc
        for family, socktype, proto_num, _, sockaddr in infos[:1]:
            with socket.socket(family, socktype, proto_num) as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind(sockaddr)
                except OSError as exc:
                    import errno

                    if exc.errno == errno.EADDRINUSE:
                        raise FactoryError(f"address {endpoint} is in use (another coordinator?); choose a free port "
                                           "or stop the process that holds it") from None
                    raise FactoryError(f"--listen {endpoint}: cannot listen there: {exc.strerror}") from None


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def secure_coordinator(args: argparse.Namespace) -> None:
    """--secure DIR: the zenoh config (TLS, credentials, ACL) from DIR, refusals counted; any
    coordinator: no endpoint reachable from other hosts without them unless --insecure."""
    import atexit
    import shutil
    import signal
    import tempfile

    import zenoh

    from factory.queue.security import check_exposure, config_getter, router_config

    if not args.listen:
        raise FactoryError("--listen ENDPOINT is required (e.g. tls/0.0.0.0:7447 with --secure DIR)")
    if args.secure:
        if args.zenoh_config:
            raise FactoryError("--secure DIR makes the zenoh config; do not also give --zenoh-config")
        private = Path(tempfile.mkdtemp(prefix="physim-secure-"))
        atexit.register(shutil.rmtree, private, True)  # the config and the refusal counts live as long as the coordinator
        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:  # a SIGTERM'd coordinator exits through atexit too
            signal.signal(signal.SIGTERM, _exit_on_sigterm)
        conf = router_config(Path(args.secure), mtls=args.mtls)
        (private / "coordinator.json5").write_text(json.dumps(conf))
        args.zenoh_config = str(private / "coordinator.json5")
        args.refusals_file = private / "refusals.json"
    zconf = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else None
    check_exposure(args.listen, config_getter(zconf), insecure=args.insecure)
    if args.secure:
        from factory.queue.refusals import start_counting

        start_counting(args.refusals_file)


def security_opts(p: argparse.ArgumentParser) -> None:
    """--secure/--mtls/--insecure of every command that serves a coordinator on --listen."""
    p.add_argument("--secure", metavar="DIR", help="TLS, credentials and access control by role from DIR (made by `factory certs DIR`)")
    p.add_argument("--mtls", action="store_true", help="with --secure: clients must also present a certificate of the CA")
    p.add_argument("--insecure", action="store_true", help="serve a non-loopback endpoint without TLS, credentials and access control")


def local_worker_args(args: argparse.Namespace, kinds: Sequence[str]) -> list[str]:
    """What local worker processes of `kinds` need to reach a --secure coordinator: the client
    config of a `factory certs` user with the roles those kinds need: `worker`, and `reader`
    too for train and register jobs, which read runs through the store API (the `trainer` user
    of the default users); else the user with the fewest roles that has them."""
    if not getattr(args, "secure", None):
        return []
    from factory.queue.jobs import REGISTER, TRAIN
    from factory.queue.security import read_roles

    folder = Path(args.secure)
    need = {"worker"} | ({"reader"} if set(kinds) & {TRAIN, REGISTER} else set())
    roles = read_roles(folder)
    fits = sorted((len(rs), u) for u, rs in roles.items() if need <= set(rs) and (folder / "clients" / f"{u}.json5").is_file())
    if not fits:
        raise FactoryError(f"{folder}: no user with the roles {'+'.join(sorted(need))} and its clients/<user>.json5; local "
                           f"{', '.join(kinds)} workers of a --secure coordinator need one (`factory certs` makes `worker` "
                           "and `trainer` (worker+reader); or --user NAME:worker+reader)")
    preferred = "trainer" if "reader" in need else "worker"
    user = preferred if any(u == preferred for _, u in fits) else fits[0][1]
    return ["--zenoh-config", str(folder / "clients" / f"{user}.json5")]


def client_session(connect: str, zenoh_config: str | None):  # type: ignore[no-untyped-def]
    """A zenoh client session to a coordinator, or a clear error when none can be opened."""
    import zenoh

    from factory.queue.session import make_config

    try:
        conf = make_config(mode="client", connect=[connect], config_file=zenoh_config)
    except zenoh.ZError as exc:
        raise FactoryError(f"--zenoh-config {zenoh_config}: not a zenoh config: {str(exc).splitlines()[0][:300]}") from exc
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        if not listening(connect):
            raise FactoryError(f"cannot reach a coordinator at {connect}: nothing listens there "
                               "(`factory up` prints the endpoint it listens on)") from exc
        # something accepts TCP there, but the zenoh session was refused: TLS or credentials
        if zenoh_config is None:
            raise FactoryError(f"the coordinator at {connect} refused the connection: no credentials given (a --secure "
                               "coordinator needs --zenoh-config with a client config of `factory certs`, e.g. "
                               "DIR/clients/reader.json5; a tls/ endpoint needs tls/ here)") from exc
        raise FactoryError(f"the coordinator at {connect} refused the connection with {zenoh_config}: wrong user or password, "
                           "a certificate of another CA, or tcp/ for a tls/ endpoint") from exc


def listening(endpoint: str, timeout_s: float = 2.0) -> bool:
    """Whether a TCP connection to a tcp/ or tls/ endpoint is accepted (True when it cannot be told: udp, quic)."""
    import socket

    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.split("?")[0].split("#")[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return True
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except OSError:
        return False


def config_user(zenoh_config: str | None) -> str | None:
    """The user a zenoh client config authenticates as (transport/auth/usrpwd/user), if any."""
    if not zenoh_config:
        return None
    import zenoh

    try:
        user = json.loads(zenoh.Config.from_file(zenoh_config).get_json("transport/auth/usrpwd/user"))
    except (zenoh.ZError, ValueError, TypeError):
        return None
    return str(user) if user else None


def run_folder(path: str) -> Path:
    from factory.store.layout import shards

    p = Path(path)
    if shards(p):
        return p
    subs = [d for d in sorted(p.iterdir()) if d.is_dir() and shards(d)] if p.is_dir() else []
    if len(subs) == 1:
        return subs[0]
    raise FactoryError(f"{p}: no MCAP shards here" + (f"; runs inside: {', '.join(d.name for d in subs)}" if subs else ""))


def progress_bar(total: int, label: str):  # type: ignore[no-untyped-def]
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[extra]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console)


def sources(paths: list[str], connect: str | None, zenoh_config: str | None = None):  # type: ignore[no-untyped-def]
    """Runs by folder, or by name from a coordinator's store API (--connect)."""
    from factory.backends.detector.data import LocalRun, RemoteRun

    if connect:
        import zenoh

        from factory.queue.session import make_config

        session = zenoh.open(make_config(mode="client", connect=[connect], config_file=zenoh_config))
        return [RemoteRun(session, p) for p in paths]
    return [LocalRun(run_folder(p)) for p in paths]


def with_render_backend(cfg: Any, backend: str | None) -> Any:
    """The configuration with `--backend` in place of its `[render] backend` (when given), refused
    by name where the backend it ends with is cycles and this host has no Blender Python."""
    from dataclasses import replace

    if backend:
        cfg = replace(cfg, render=replace(cfg.render, backend=backend))
    if cfg.render.backend == "cycles":
        from factory.backends.blender import cycles_unavailable

        if (why := cycles_unavailable()) is not None:
            raise FactoryError(f"the cycles backend (--backend cycles or [render] backend) cannot run here: {why}")
    return cfg
