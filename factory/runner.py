"""The generic worker loop: claim -> handle -> ship result, with lease renewal and liveliness.

Stateless: nothing is written locally; a process-level `ctx` dict only caches expensive
resources (a renderer) between jobs.
"""

from __future__ import annotations

import importlib
import logging
import os
import signal
import socket
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from typing import Any

import zenoh

from factory.errors import Fatal, Retry
from factory.transport import keys
from factory.transport.session import make_config, payload_bytes
from schemas import physim_pb2 as pbm

log = logging.getLogger(__name__)

Handler = Callable[[pbm.Job, dict[str, Any]], bytes]

BUILTIN_HANDLERS = {
    "simulate": "workers.simulate.handler:handle",
    "render": "workers.render.handler:handle",
    "noop": "factory.runner:noop_handler",
    "train": "workers.train.handler:handle",
    "register": "workers.register.handler:handle",
}


def noop_handler(job: pbm.Job, ctx: dict[str, Any]) -> bytes:
    """Does nothing; for dispatch benchmarks."""
    return b""


def load_handler(spec: str) -> Handler:
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)  # type: ignore[no-any-return]


class Worker:
    def __init__(self, connect: list[str], kinds: list[str], *, run: str = "*", worker_id: str | None = None,
                 handlers: dict[str, str] | None = None, idle_max_s: float = 0.5, exit_when_done: bool = False,
                 max_jobs: int | None = None, zenoh_config: str | None = None) -> None:
        self.zenoh_config = zenoh_config
        self.connect = connect
        self.kinds = kinds
        self.run = run
        self.worker_id = worker_id or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        specs = {**BUILTIN_HANDLERS, **(handlers or {})}
        unknown = [k for k in kinds if k not in specs]
        if unknown:
            raise ValueError(f"no handler for kinds {unknown}; known: {sorted(specs)}")
        self._handler_specs = specs
        self._handlers: dict[str, Handler] = {}
        # torch must be loaded before the EGL renderer's libraries (the reverse order crashes
        # torchvision's import), so the torch handlers (train, register) are imported first.
        for kind in sorted(kinds, key=lambda k: k not in ("train", "register")):
            self.handler(kind)

        self.idle_max_s = idle_max_s
        self.exit_when_done = exit_when_done
        self.max_jobs = max_jobs
        self.ctx: dict[str, Any] = {}
        self.stop = threading.Event()
        self.jobs_done = 0
        self._tokens: dict[tuple[str, str], Any] = {}
        self._current: tuple[str, bytes, float, float] | None = None  # lease key, lease, lease_s, last put
        self._current_lock = threading.Lock()
        self._halt_renewer = threading.Event()

    def warm_up(self) -> None:
        """Let handlers prepare expensive resources (the EGL renderer) before the first claim."""
        for kind in self.kinds:
            module = importlib.import_module(self._handler_specs[kind].partition(":")[0])
            if hasattr(module, "warm_up"):
                module.warm_up(self.ctx)

    def handler(self, kind: str) -> Handler:
        if kind not in self._handlers:
            self._handlers[kind] = load_handler(self._handler_specs[kind])
        return self._handlers[kind]

    def install_signal_handlers(self) -> None:
        def on_term(signum: int, frame: Any) -> None:
            log.warning("signal %d: finishing the current job, then exiting", signum)
            self.stop.set()
        signal.signal(signal.SIGTERM, on_term)
        signal.signal(signal.SIGINT, on_term)

    def _open(self) -> zenoh.Session | None:
        """Connect, waiting for the coordinator (or router) to come up."""
        delay = 0.1
        while not self.stop.is_set():
            try:
                return zenoh.open(make_config(mode="client", connect=self.connect, config_file=self.zenoh_config))
            except Exception as exc:  # noqa: BLE001 - nobody listening yet
                log.info("cannot reach %s yet: %s", self.connect, exc)
                self.stop.wait(delay)
                delay = min(2.0, delay * 2)
        return None

    def serve(self) -> int:
        self.warm_up()
        session = self._open()
        if session is None:
            return 0
        with session:
            self.session = session
            self.ctx["session"] = session  # handlers that read the store API (train) use it
            renewer = threading.Thread(target=self._renew_leases, args=(session,), daemon=True)
            renewer.start()
            idle = 0.01
            done_seen: set[str] = set()
            turn = 0
            while not self.stop.is_set():
                job = None
                for k in range(len(self.kinds)):
                    kind = self.kinds[(turn + k) % len(self.kinds)]
                    job, reason = self._claim(session, kind)
                    if job is not None:
                        break
                    if reason == "done":
                        done_seen.add(kind)
                turn += 1
                if job is None:
                    if self.exit_when_done and len(done_seen) == len(self.kinds):
                        break
                    self.stop.wait(idle)
                    idle = min(self.idle_max_s, idle * 2)
                    continue
                idle = 0.01
                done_seen.clear()
                while job is not None:  # the ack of each result may carry the next job
                    job = self._work(session, job)
                    self.jobs_done += 1
                    if self.max_jobs is not None and self.jobs_done >= self.max_jobs:
                        self.stop.set()
                    if self.stop.is_set():
                        break
            self._halt_renewer.set()
            renewer.join()
            for token in self._tokens.values():
                token.undeclare()
        return 0

    def _renew_leases(self, session: zenoh.Session) -> None:
        """One thread renews the lease of whatever job is running."""
        while not self._halt_renewer.is_set():
            with self._current_lock:
                current = self._current
            period = 0.05
            if current is not None:
                key, lease, lease_s, since = current
                period = max(0.05, lease_s / 3)
                if time.monotonic() - since >= period:
                    try:
                        session.put(key, lease)
                    except Exception:  # noqa: BLE001
                        pass
                    with self._current_lock:
                        if self._current is current:
                            self._current = (key, lease, lease_s, time.monotonic())
            self._halt_renewer.wait(min(period, 0.05))

    def _claim(self, session: zenoh.Session, kind: str) -> tuple[pbm.Job | None, str]:
        req = pbm.ClaimRequest(worker_id=self.worker_id, kind=kind).SerializeToString()
        try:
            replies = session.get(keys.claim(self.run, kind), payload=req, timeout=5.0)
            for reply in replies:
                if reply.ok is None:
                    continue
                msg = pbm.ClaimReply.FromString(payload_bytes(reply.ok))
                if msg.has_job:
                    return msg.job, ""
                if msg.reason == "no-liveliness" and msg.run:
                    stale = self._tokens.pop((msg.run, kind), None)
                    if stale is not None:  # a restarted coordinator never saw it: declare again
                        stale.undeclare()
                    self._token(session, msg.run, kind)
                    time.sleep(0.02)  # let the token reach the coordinator
                    return self._claim(session, kind)
                return None, msg.reason
        except Exception as exc:  # noqa: BLE001 - no coordinator reachable right now
            log.debug("claim failed: %s", exc)
        return None, "unreachable"

    def _token(self, session: zenoh.Session, run: str, kind: str) -> None:
        if (run, kind) not in self._tokens:
            self._tokens[(run, kind)] = session.liveliness().declare_token(keys.alive(run, kind, self.worker_id))

    def _work(self, session: zenoh.Session, job: pbm.Job) -> pbm.Job | None:
        """Run one job, ship its result; returns the next job if the ack carried one."""
        lease = pbm.Lease(job_id=job.job_id, worker_id=self.worker_id, attempt=job.attempt).SerializeToString()
        with self._current_lock:
            self._current = (keys.lease(job.run, job.job_id), lease, job.lease_s or 10.0, time.monotonic())
        t0 = time.perf_counter()
        res = pbm.Result(job_id=job.job_id, worker_id=self.worker_id, attempt=job.attempt)
        try:
            res.payload = self.handler(job.kind)(job, self.ctx)
            res.status = pbm.Result.OK
        except Retry as exc:
            res.status, res.error, res.retry_delay_s = pbm.Result.RETRY, str(exc), exc.delay_s or 0.0
        except Fatal as exc:
            res.status, res.error = pbm.Result.FATAL, str(exc)
        except Exception as exc:  # noqa: BLE001 - reported to the coordinator, which retries
            res.status = pbm.Result.ERROR
            res.error = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}"
        res.duration_s = time.perf_counter() - t0
        if not self.stop.is_set() and (self.max_jobs is None or self.jobs_done + 1 < self.max_jobs):
            res.next_kind = job.kind
        try:
            ack = self._ship(session, job, res.SerializeToString())
        finally:
            with self._current_lock:
                self._current = None
        if ack is not None and ack.next.has_job and not self.stop.is_set():
            return ack.next.job
        return None

    def _ship(self, session: zenoh.Session, job: pbm.Job, data: bytes) -> pbm.ResultAck | None:
        """Retry until the coordinator answers: an ack (only after storing) or a refusal."""
        delay = 0.1
        key = keys.result(job.run, job.job_id)
        attempts = 0
        while True:
            attempts += 1
            try:
                for reply in session.get(key, payload=data, timeout=60.0):
                    if reply.ok is None:
                        continue
                    ack = pbm.ResultAck.FromString(payload_bytes(reply.ok))
                    if not ack.accepted:  # a refusal is an answer: shipping it again would change nothing
                        log.warning("result of %s not accepted: %s", job.job_id, ack.reason)
                    return ack
            except Exception as exc:  # noqa: BLE001
                log.warning("shipping %s failed: %s", job.job_id, exc)
            if self.stop.is_set() and attempts >= 5:
                log.error("giving up shipping %s at shutdown; its lease will lapse", job.job_id)
                return None
            time.sleep(delay)
            delay = min(5.0, delay * 2)
