"""Commands that run the factory: up, coordinator, certs, worker, status, cancel."""

from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path

from rich.markup import escape

from factory.cli.common import (
    REGISTER_METHODS,
    at_least,
    check_free,
    check_listen,
    client_session,
    config_user,
    console,
    coordinator_from_args,
    cores_each,
    free_port,
    listening,
    log_level,
    plural,
    print_json,
    print_table,
    progress,
    security_opts,
    serve_locally,
    summary,
    summary_if_complete,
)
from factory.errors import FactoryError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # where `factory coordinator` listens without --listen


def _cmd_up(args: argparse.Namespace) -> int:
    endpoint = f"tcp/127.0.0.1:{args.port or free_port()}"
    check_free([endpoint])  # before the run folder and its job table exist
    cfg, coord = coordinator_from_args(args, [endpoint])
    console.print(f"coordinator for run [bold]{coord.run}[/] on {endpoint} (factory status --connect {endpoint}); data in {coord.folder}")
    out = serve_locally(coord, args.workers, endpoint)
    if args.pipeline == "self-learn":
        from factory.pipelines.selflearn import round_report, write_round_report

        report = round_report(coord.folder, coord.pipeline.spec, coord.cfg.class_names)
        files = write_round_report(report, coord.folder)
        console.print((coord.folder / "selflearn.md").read_text())
        out["self_learn"] = {"rounds": report["rounds"], "files": [str(f) for f in files]}
    print_json(out)
    return 0 if out["failures"] == 0 else 1


def _cmd_certs(args: argparse.Namespace) -> int:
    from factory.queue.security import make_certs, parse_users

    users = parse_users(args.user) if args.user else None
    info = make_certs(Path(args.folder), args.host, users, days=args.days, mtls=args.mtls)
    console.print(f"[green]wrote[/] {args.folder}: CA, coordinator certificate for {', '.join(info['hosts'])}, "
                  f"users {', '.join(f'{u} ({chr(43).join(r)})' for u, r in info['users'].items())}")
    console.print(f"  coordinator: factory coordinator --secure {args.folder} --listen tls/0.0.0.0:7447 ...")
    console.print(f"  worker:      factory worker --connect tls/HOST:7447 --zenoh-config {args.folder}/clients/worker.json5")
    console.print(f"  keep {args.folder}/ca.key off every host; give each host only its clients/<user>.json5 and ca.crt")
    print_json(info)
    return 0


def _cmd_coordinator(args: argparse.Namespace) -> int:
    import time

    check_listen(args)  # (--connect submits the run to a fleet: a peer of its router)
    cfg, coord = coordinator_from_args(args, args.listen or [])
    if args.connect:
        coord.mode, coord.connect = "peer", [args.connect]
    where = f"joined the router at {args.connect}" if args.connect else f"listening on {', '.join(args.listen)}"
    t0 = time.time()
    done = None if args.keep_serving else summary_if_complete(coord)  # --keep-serving: status and reads go on
    if done is not None:
        print_json(done)
        return 0 if done["failures"] == 0 else 1
    with coord:
        console.print(f"coordinator for run [bold]{coord.run}[/] {where}; data in {coord.folder}")
        progress(coord)
        out = summary(coord, time.time() - t0)
        coord.linger()  # workers still connected hear that the run is done before we go
        while args.keep_serving:
            time.sleep(1)
    print_json(out)
    return 0 if out["failures"] == 0 else 1


def _cmd_worker(args: argparse.Namespace) -> int:
    import multiprocessing as mp

    from factory.queue.worker import Worker

    if not logging.getLogger().handlers:  # a process of `-n N` (spawned): the log level of the command
        logging.basicConfig(level=log_level(args), format="%(levelname)s %(name)s: %(message)s")
    handlers = dict(h.split("=", 1) for h in args.handler)
    kinds = [k for k in args.kinds.split(",") if k]
    if args.n > 1:
        import signal

        procs = []
        for i in range(args.n):
            a = argparse.Namespace(**{**vars(args), "n": 1, "processes": args.n, "id": f"{args.id}-{i}" if args.id else None})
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
               zenoh_config=args.zenoh_config, batch_max=args.batch_max,
               threads=args.threads or cores_each(args.processes))
    w.install_signal_handlers()
    return w.serve()


def _cmd_status(args: argparse.Namespace) -> int:
    import zenoh
    from rich.table import Table

    from factory.queue import keys
    from factory.queue.session import payload_bytes

    replies = []
    endpoints = coordinator_endpoints(args)
    for endpoint in endpoints:
        with client_session(endpoint, args.zenoh_config) as s:
            replies += [json.loads(payload_bytes(r.ok)) for r in s.get(keys.status(args.run), timeout=5.0, target=zenoh.QueryTarget.ALL,
                                                                      consolidation=zenoh.ConsolidationMode.NONE) if r.ok is not None]
    if not replies:
        where = ", ".join(endpoints)
        user = config_user(args.zenoh_config)
        roles = user_roles(args.zenoh_config, user)
        if roles is not None and not {"reader", "admin"} & set(roles):
            raise FactoryError(f"the coordinator at {where} refused the status query of user {user!r} (roles: "
                               f"{'+'.join(roles) or 'none'}): status needs the reader or admin role, e.g. "
                               f"--zenoh-config {Path(args.zenoh_config).parent / 'reader.json5'}")
        why = (f"connected as user {user!r}; a user without the reader or admin role is refused status by the "
               "coordinator's access control" if user else "connected, but nothing replied")
        console.print(f"[red]no coordinator of run {args.run!r} answered at {where}[/] ({why})")
        return 1
    for st in replies:
        t = Table(title=f"run {st['run']}: {plural(len(st['workers']), 'live worker')}, {plural(st['images'], 'image')}, "
                        f"{st['images_per_s']:.2f} images/s")
        for col in ("kind", "queued", "leased", "done", "failed"):
            t.add_column(col)
        for kind, c in sorted(st["counts"].items()):
            t.add_row(kind, *(str(c.get(s, 0)) for s in ("queued", "leased", "done", "failed")))
        print_table(t)
        if st.get("cancelled"):
            console.print(f"[red]run {st['run']} was {st['cancelled']}[/]")
        for f in st["failures"][:10]:
            console.print(f"[red]failed[/] {f['job_id']} ({f['attempts']} attempts): {escape(f['error'].strip().splitlines()[0]) if f['error'] else ''}")
        if st.get("failed", 0) > 10:
            console.print(f"[red]... {st['failed'] - 10} more failed jobs[/] (`factory inspect` on the run folder lists them)")
        if st["rejected"]:
            console.print(f"rejected messages: {st['rejected']}")
        if st.get("refused"):
            console.print(f"[yellow]refused by the transport[/] (authentication, TLS, access control): {st['refused']}")
        for backend in st.get("unserved_backends", []):
            console.print(f"[yellow]waiting:[/] render jobs are drawn with {backend} and no worker here renders with {backend} "
                          f"(start one where Blender's Python with bpy is: `make setup`, or set PHYSIM_BLENDER_PYTHON)")
        for kind in st.get("unserved_kinds", []):
            console.print(f"[yellow]waiting:[/] {kind} jobs are queued and no live worker serves {kind} "
                          f"(start one: factory worker --connect ... --kinds {kind})")
    if args.json:
        print_json(replies)
    return 0


def _cmd_cancel(args: argparse.Namespace) -> int:
    import getpass

    from factory.queue import keys
    from factory.queue.session import payload_bytes

    req = json.dumps({"run": args.run, "reason": args.reason, "by": getpass.getuser()}).encode()
    args.connect = coordinator_endpoints(args)[0]
    with client_session(args.connect, args.zenoh_config) as s:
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
    print_json(answers)
    return 0


def coordinator_endpoints(args: argparse.Namespace) -> list[str]:
    """Where to ask: --connect; else the live coordinators noted in the run folders under
    --runs (of --run); else the port `factory coordinator` listens on by default, if taken."""
    if args.connect:
        return [args.connect]
    from factory.coordinator.address import ADDRESS_FILE, noted_addresses

    found = noted_addresses(Path(args.out), args.run)
    if not found:
        if listening(DEFAULT_ENDPOINT):
            return [DEFAULT_ENDPOINT]
        of = f" of run {args.run!r}" if args.run != "*" else ""
        raise FactoryError(f"no running coordinator{of} found: none noted in {Path(args.out) / '*' / ADDRESS_FILE} and nothing "
                           f"listens on {DEFAULT_ENDPOINT}; give --connect ENDPOINT (the one `factory up` or `factory "
                           "coordinator` printed) or --runs DIR, the data folder the run was started with")
    for a in found:
        if a.secure and not args.zenoh_config:
            raise FactoryError(f"the coordinator of run {a.run!r} at {a.endpoints[0]} serves TLS with credentials: give "
                               "--zenoh-config with a reader's or admin's client config (DIR/clients/reader.json5 of `factory certs`)")
    return [a.endpoints[0] for a in found]


def user_roles(zenoh_config: str | None, user: str | None) -> tuple[str, ...] | None:
    """The roles of `user` when its client config lies in a `factory certs` folder (DIR/clients/USER.json5
    beside DIR/roles.json); None when they cannot be told."""
    if not (zenoh_config and user):
        return None
    from factory.queue.security import read_roles

    folder = Path(zenoh_config).resolve().parent.parent
    if not (folder / "roles.json").is_file():
        return None
    try:
        return read_roles(folder).get(user)
    except FactoryError:
        return None


def runs_opt(sp: argparse.ArgumentParser, help_: str) -> None:
    """--runs: the folder that holds runs (a run is RUNS/<name>). Every other command's --out is
    what it writes itself (a run folder, a PNG, a report folder); --out is still accepted here,
    unlisted, for scripts written before the two were named apart."""
    sp.add_argument("--runs", dest="out", default="runs", metavar="DIR", help=help_)
    sp.add_argument("--out", dest="out", help=argparse.SUPPRESS)


def run_opts(sp: argparse.ArgumentParser) -> None:
    """The options of every command that starts a run (up, coordinator)."""
    from factory.pipelines.generate import GENERATORS

    sp.add_argument("--config", help="scene configuration (TOML)")
    runs_opt(sp, "the data folder: the run goes to DIR/<name>")
    sp.add_argument("--scenes", type=at_least(1), help="override num_scenes")
    sp.add_argument("--lease-s", type=float, default=30.0,
                    help="a job whose lease is not renewed for this long is requeued (a dead worker's jobs are requeued at once by liveliness)")
    sp.add_argument("--max-attempts", type=at_least(1), default=3, help="attempts of a job before it is recorded as failed")
    sp.add_argument("--train-steps", type=at_least(0), default=0, help="then train a detector on the run as a train job")
    sp.add_argument("--pipeline", default="generate", choices=[*GENERATORS, "self-learn"],
                    help="generator: the config as written, or one of Table I's (the run is named <name>-<pipeline>); "
                         "self-learn: synthetic -> train -> label --captures -> retrain, --rounds times")
    sp.add_argument("--captures", help="self-learn: the training captures (an imported real or a reality run)")
    sp.add_argument("--holdout", help="self-learn: the held-out split each round's detector is evaluated on")
    sp.add_argument("--rounds", type=at_least(1), default=1, help="self-learn: label-and-retrain rounds")
    sp.add_argument("--method", default="lcp-hypotheses", choices=REGISTER_METHODS, help="self-learn: registration method")
    sp.add_argument("--param", action="append", default=[], help="self-learn: register parameter KEY=VALUE")
    sp.add_argument("--background", default="", help="self-learn: scan of the empty surface (PLY)")
    sp.add_argument("--reference", help="test_distribution: a real run with 6D poses (e.g. a `factory import bop` run)")


def add_parsers(sub) -> None:  # type: ignore[no-untyped-def]
    """Add the subparsers of up, coordinator, certs, worker, status, cancel."""
    up = sub.add_parser("up", help="coordinator + N local workers: the embedded default")
    run_opts(up)
    up.add_argument("--workers", type=at_least(1, "; for workers on other machines start `factory coordinator --listen tcp/0.0.0.0:7447` "
                                                  "and on each of them `factory worker --connect tcp/HOST:7447`"), default=2,
                    help="local worker processes (for remote workers: factory coordinator --listen E, factory worker --connect E)")
    up.add_argument("--port", type=int, default=0, help="loopback port (default: a free one)")
    up.set_defaults(func=_cmd_up)
    co = sub.add_parser("coordinator", help="serve a run to workers on other machines")
    run_opts(co)
    co.add_argument("--listen", action="append", default=None, help="zenoh endpoint, e.g. tcp/0.0.0.0:7447")
    co.add_argument("--keep-serving", action="store_true", help="keep serving (status, store reads) after the run is done, until killed")
    co.add_argument("--resume", help="continue this run folder with the configuration and pipeline stored in it")
    co.add_argument("--zenoh-config", help="zenoh JSON5 file (see deploy/coordinator.json5)")
    co.add_argument("--connect", help="submit this run to a running fleet: join the zenoh router at this endpoint "
                                      "(a secure one: --zenoh-config with the admin's client config)")
    security_opts(co)
    co.set_defaults(func=_cmd_coordinator)
    ce = sub.add_parser("certs", help="a CA, the coordinator's certificate, users with roles and zenoh configs, for --secure")
    ce.add_argument("folder", help="folder to write the CA, certificates, users and clients/<user>.json5 to")
    ce.add_argument("--host", action="append", default=[], help="a name or address workers use to reach the coordinator (repeatable)")
    ce.add_argument("--user", action="append", default=[], metavar="NAME:ROLE[+ROLE]",
                    help="a user and its roles (worker, reader, admin); default: worker, trainer (worker+reader), reader, admin")
    ce.add_argument("--days", type=at_least(1), default=365, help="validity of the certificates in days")
    ce.add_argument("--mtls", action="store_true", help="also a client certificate per user (for --mtls coordinators)")
    ce.set_defaults(func=_cmd_certs)
    wk = sub.add_parser("worker", help="a stateless worker")
    wk.add_argument("--connect", action="append", required=True, help="coordinator or router endpoint")
    wk.add_argument("--kinds", default="simulate,render", help="job kinds to serve, comma-separated: simulate, render, train, register")
    wk.add_argument("-n", type=at_least(1), default=1, help="worker processes")
    wk.add_argument("--run", default="*", help="serve only this run")
    wk.add_argument("--id", default=None, help="worker id in status and leases (default: host and process id; -n N appends -0, -1, ...)")
    wk.add_argument("--handler", action="append", default=[], metavar="KIND=MODULE:FUNCTION",
                    help="serve KIND with this handler instead of the built-in one (repeatable)")
    wk.add_argument("--exit-when-done", action="store_true", help="exit once the coordinator says the run is done")
    wk.add_argument("--zenoh-config", help="zenoh JSON5 file (see deploy/worker.json5)")
    wk.add_argument("--batch-max", type=int, default=32,
                    help="most jobs claimed and acknowledged at once (jobs under 50 ms are batched; 1: never)")
    wk.add_argument("--threads", type=at_least(1), default=None,
                    help="threads per job where its handler can use them: the register search (the same labels on any number); "
                         "default: the host's cores shared among the -n processes")
    wk.set_defaults(func=_cmd_worker, processes=1)
    stp = sub.add_parser("status", help="per kind: queued, leased, done, failed; workers; images/s")
    stp.add_argument("--connect", default=None,
                     help="the coordinator's (or router's) endpoint; default: the coordinators running for the run folders "
                          f"under --runs, else {DEFAULT_ENDPOINT}")
    runs_opt(stp, "without --connect: the data folder the runs were started with (their --runs)")
    stp.add_argument("--run", default="*", help="only this run (*: every run the coordinator serves)")
    stp.add_argument("--json", action="store_true", help="then the status replies as one JSON line on stdout")
    stp.add_argument("--zenoh-config", help="zenoh JSON5 config (TLS, credentials)")
    stp.set_defaults(func=_cmd_status)
    ca = sub.add_parser("cancel", help="cancel a run: its unfinished jobs fail with the reason (admin role)")
    ca.add_argument("--connect", default=None,
                    help=f"the coordinator's (or router's) endpoint; default: the run's coordinator noted under --runs, else {DEFAULT_ENDPOINT}")
    runs_opt(ca, "without --connect: the data folder the run was started with (its --runs)")
    ca.add_argument("--run", required=True, help="the run to cancel")
    ca.add_argument("--reason", default="", help="recorded with every cancelled job")
    ca.add_argument("--zenoh-config", help="zenoh JSON5 config (TLS, the admin's credentials)")
    ca.set_defaults(func=_cmd_cancel)
