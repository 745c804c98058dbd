"""The generic worker loop: claim -> handle -> ship result, with lease renewal and liveliness.

Stateless: nothing is written locally; a process-level `ctx` dict only caches expensive
resources (a renderer) between jobs.
"""

from __future__ import annotations

import importlib
import logging
import os
import secrets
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
from factory.queue import keys
from factory.queue.session import make_config, payload_bytes
from schemas import physim_pb2 as pbm

log = logging.getLogger(__name__)
CLAIM_TIMEOUT_S = 30.0

Handler = Callable[[pbm.Job, dict[str, Any]], bytes]

BUILTIN_HANDLERS = {
    "simulate": "factory.handlers.simulate:handle",
    "render": "factory.handlers.render:handle",
    "noop": "factory.queue.worker:noop_handler",
    "train": "factory.handlers.train:handle",
    "register": "factory.handlers.register:handle",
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
                 max_jobs: int | None = None, zenoh_config: str | None = None, batch_max: int = 32,
                 batch_target_s: float = 0.05, threads: int = 1) -> None:
        self.zenoh_config = zenoh_config
        self.connect = connect
        self.kinds = kinds
        self.run = run
        self.worker_id = worker_id or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        # this process's secret, sent only in claims: a job whose claim reply was lost is handed
        # again only to the session that claimed it, never to another naming the same worker id
        self.claimant = secrets.token_bytes(32)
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

        # what a render worker can draw beyond pybullet's backends (cycles, where Blender's Python
        # with bpy is): claims say it, and the coordinator hands a run's render jobs only to a
        # worker that can draw them
        self.render_backends: list[str] = []
        self._lacking: dict[str, str] = {}  # backend -> why this host cannot run it
        if "render" in kinds:  # the render handler knows what its host has
            module = importlib.import_module(specs["render"].partition(":")[0])
            if hasattr(module, "render_backends"):
                self.render_backends, self._lacking = module.render_backends()
        self._told: set[tuple[str, str]] = set()  # (run, reason) refusals logged once
        self.idle_max_s = idle_max_s
        self.exit_when_done = exit_when_done
        self.max_jobs = max_jobs
        # threads a job may use where its handler can (the register search: the same labels on any number)
        self.ctx: dict[str, Any] = {"threads": max(1, threads)}
        self.stop = threading.Event()
        self.jobs_done = 0
        self._tokens: dict[tuple[str, str], Any] = {}
        # every job this worker holds (running, queued or with its result unacknowledged):
        # job_id -> (lease key, lease, lease_s, last put); one thread renews them all
        self._held: dict[str, tuple[str, bytes, float, float]] = {}
        self._current_lock = threading.Lock()
        # Batching: jobs shorter than batch_target_s are claimed and acknowledged several at a
        # time (up to batch_max), so short jobs cost one round trip per batch, not per job.
        self.batch_max = max(1, batch_max)
        self.batch_target_s = batch_target_s
        self._durations: list[float] = []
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
            log.info("signal %d: finishing the current job, then exiting", signum)  # the usual end of a local worker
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
            log.info("worker %s serves %s jobs of run %s at %s", self.worker_id, ",".join(self.kinds), self.run, ",".join(self.connect))
            self.session = session
            self.ctx["session"] = session  # handlers that read the store API (train) use it
            renewer = threading.Thread(target=self._renew_leases, args=(session,), daemon=True)
            renewer.start()
            idle = 0.01
            done_seen: set[str] = set()
            turn = 0
            while not self.stop.is_set():
                jobs: list[pbm.Job] = []
                for k in range(len(self.kinds)):
                    kind = self.kinds[(turn + k) % len(self.kinds)]
                    jobs, reason = self._claim(session, kind)
                    if jobs:
                        break
                    if reason == "done":
                        done_seen.add(kind)
                turn += 1
                if not jobs:
                    if self.exit_when_done and len(done_seen) == len(self.kinds):
                        break
                    self.stop.wait(idle)
                    idle = min(self.idle_max_s, idle * 2)
                    continue
                idle = 0.01
                done_seen.clear()
                self._run_jobs(session, jobs)  # the acks may carry the next jobs
            self._halt_renewer.set()
            renewer.join()
            for token in self._tokens.values():
                token.undeclare()
        blender = self.ctx.pop("blender", None)  # the cycles backend's child process and its scratch folder
        if blender is not None:
            blender.close()
        return 0

    def _renew_leases(self, session: zenoh.Session) -> None:
        """One thread renews the lease of whatever job is running."""
        while not self._halt_renewer.is_set():
            with self._current_lock:
                held = list(self._held.items())
            for job_id, entry in held:
                key, lease, lease_s, since = entry
                late = time.monotonic() - since
                if late >= lease_s * 0.8:  # this thread was starved (e.g. native code holding the GIL)
                    log.warning("lease of %s renewed %.1f s after the last (lease %.0f s)", job_id, late, lease_s)
                if late >= max(0.05, lease_s / 3):
                    try:
                        session.put(key, lease)
                    except Exception:  # noqa: BLE001
                        pass
                    with self._current_lock:
                        if self._held.get(job_id) is entry:
                            self._held[job_id] = (key, lease, lease_s, time.monotonic())
            self._halt_renewer.wait(0.05)

    def _batch_size(self) -> int:
        """How many jobs to claim at once: about batch_target_s of work, by recent durations."""
        if not self._durations:
            return 1
        mean = sum(self._durations) / len(self._durations)
        k = self.batch_max if mean <= 0 else int(self.batch_target_s / mean)
        if self.max_jobs is not None:
            k = min(k, self.max_jobs - self.jobs_done)
        return max(1, min(self.batch_max, k))

    def _claim(self, session: zenoh.Session, kind: str, retries: int = 3) -> tuple[list[pbm.Job], str]:
        """Jobs of `kind` from every coordinator that answers (with `--run *`, each run of the
        fleet's router answers: the jobs of all of them are held and done), or why there are
        none: "done" only when every run that answered is done."""
        req = pbm.ClaimRequest(worker_id=self.worker_id, kind=kind, max_jobs=self._batch_size(),
                               claimant=self.claimant, render_backends=self.render_backends).SerializeToString()
        jobs: list[pbm.Job] = []
        reasons: list[str] = []
        declared = False
        try:
            # a claim answered after we stop waiting is not lost: the next claim gets it again
            # every run's coordinator answers a claim on run "*": no consolidation (their replies
            # would share the query's key), all of them asked
            replies = session.get(keys.claim(self.run, kind), payload=req, timeout=CLAIM_TIMEOUT_S,
                                  target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)
            for reply in replies:
                if reply.ok is None:
                    continue
                msg = pbm.ClaimReply.FromString(payload_bytes(reply.ok))
                if msg.has_job:
                    for job in (msg.job, *msg.more):
                        self._hold(job)
                        jobs.append(job)
                elif msg.reason == "no-liveliness" and msg.run:
                    stale = self._tokens.pop((msg.run, kind), None)
                    if stale is not None:  # a restarted coordinator never saw it: declare again
                        stale.undeclare()
                    self._token(session, msg.run, kind)
                    declared = True
                else:
                    if msg.reason.startswith("needs-backend "):
                        self._tell_lacking(msg.run, msg.reason)
                    reasons.append(msg.reason)
        except Exception as exc:  # noqa: BLE001 - no coordinator reachable right now
            log.debug("claim failed: %s", exc)
        if jobs:
            return jobs, ""
        if declared:  # a run we had no token for: ask again once the token has reached it
            if retries > 0:
                time.sleep(0.02)
                return self._claim(session, kind, retries - 1)
            return [], "no-liveliness"
        if not reasons:
            return [], "unreachable"
        return [], "done" if all(r == "done" for r in reasons) else next(r for r in reasons if r != "done")

    def _tell_lacking(self, run: str, reason: str) -> None:
        """Say once per run why its render jobs are left to others: the backend, and why this host lacks it."""
        backend = reason.split(" ", 2)[1].rstrip(":")
        if (run, backend) in self._told:
            return
        self._told.add((run, backend))
        why = self._lacking.get(backend, "the coordinator did not hear that this worker has it")
        log.warning("run %s renders with %s, which this worker cannot run (%s): its render jobs are left to a worker "
                    "that can (no worker here renders with %s)", run, backend, why, backend)

    def _token(self, session: zenoh.Session, run: str, kind: str) -> None:
        if (run, kind) not in self._tokens:
            self._tokens[(run, kind)] = session.liveliness().declare_token(keys.alive(run, kind, self.worker_id))

    def _hold(self, job: pbm.Job) -> None:
        lease = pbm.Lease(job_id=job.job_id, worker_id=self.worker_id, attempt=job.attempt,
                          grant_token=job.grant_token).SerializeToString()
        with self._current_lock:
            self._held[job.job_id] = (keys.lease(job.run, job.job_id), lease, job.lease_s or 10.0, time.monotonic())

    def _release(self, *job_ids: str) -> None:
        with self._current_lock:
            for j in job_ids:
                self._held.pop(j, None)

    def _wants_more(self) -> bool:
        return not self.stop.is_set() and (self.max_jobs is None or self.jobs_done < self.max_jobs)

    def _run_jobs(self, session: zenoh.Session, jobs: list[pbm.Job]) -> None:
        """Run held jobs in order; results of short jobs go back several to a query. Every ack
        may carry the next jobs, which join the queue."""
        queue = list(jobs)
        pending: list[tuple[pbm.Job, pbm.Result]] = []
        while True:
            if queue and not self.stop.is_set():
                pending.append((queue[0], self._execute(queue.pop(0))))
                self.jobs_done += 1
                if self.max_jobs is not None and self.jobs_done >= self.max_jobs:
                    self.stop.set()
                if (queue and len(pending) < self._batch_size() and not self.stop.is_set()
                        and queue[0].run == pending[-1][0].run):
                    continue  # the batch is not full yet (a batch holds the results of one run)
            if pending:
                more = not queue and self._wants_more()
                queue += self._ship_pending(session, pending, ask=more)
                pending = []
            if self.stop.is_set() or not queue:
                self._give_back(session, queue)
                return

    def _execute(self, job: pbm.Job) -> pbm.Result:
        t0 = time.perf_counter()
        res = pbm.Result(job_id=job.job_id, worker_id=self.worker_id, attempt=job.attempt, grant_token=job.grant_token)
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
        self._durations = (self._durations + [res.duration_s])[-16:]
        return res

    def _ship_pending(self, session: zenoh.Session, pending: list[tuple[pbm.Job, pbm.Result]], *, ask: bool) -> list[pbm.Job]:
        """Ship results (one alone, or a ResultBatch); returns the next jobs the ack carried."""
        job, last = pending[-1]
        if ask:
            last.next_kind, last.next_max_jobs = job.kind, self._batch_size()
        try:
            if len(pending) == 1:
                ack = self._ship(session, job, last.SerializeToString())
                nxt = ack.next if ack is not None else None
            else:
                batch = pbm.ResultBatch(results=[r for _, r in pending])
                back = self._ship_batch(session, job.run, batch.SerializeToString(), len(pending))
                nxt = back.next if back is not None else None
        finally:
            self._release(*(j.job_id for j, _ in pending))
        if nxt is None or not nxt.has_job:
            return []
        jobs = [nxt.job, *nxt.more]
        for j in jobs:
            self._hold(j)
        if self.stop.is_set():  # handed to us as we stop: given back at once
            self._give_back(session, jobs)
            return []
        return jobs

    def _give_back(self, session: zenoh.Session, jobs: list[pbm.Job]) -> None:
        """Jobs held but never started (the worker is stopping): released to their coordinators,
        which queue them again without counting an attempt (a release is not a failure)."""
        by_run: dict[str, list[pbm.Result]] = {}
        for j in jobs:
            by_run.setdefault(j.run, []).append(pbm.Result(job_id=j.job_id, worker_id=self.worker_id, attempt=j.attempt,
                                                           status=pbm.Result.RELEASE, grant_token=j.grant_token))
        try:
            for run, results in by_run.items():
                for i in range(0, len(results), 64):  # a ResultBatch holds up to 64 results
                    part = pbm.ResultBatch(results=results[i:i + 64]).SerializeToString()
                    try:
                        for _ in session.get(keys.result(run, keys.RESULT_BATCH), payload=part, timeout=5.0):
                            pass
                    except Exception as exc:  # noqa: BLE001 - unreleased: requeued when our token goes
                        log.warning("releasing %d unstarted jobs of run %s failed: %s", len(results), run, exc)
        finally:
            self._release(*(j.job_id for j in jobs))

    def _ship_batch(self, session: zenoh.Session, run: str, data: bytes, n: int) -> pbm.ResultBatchAck | None:
        """Like _ship, for a ResultBatch: an answer with one ack per result, or a refusal."""
        back = self._ask(session, keys.result(run, keys.RESULT_BATCH), data, f"a batch of {n} results",
                         pbm.ResultBatchAck.FromString)
        if back is not None and len(back.acks) != n:  # refused as a whole (e.g. a stopped coordinator)
            log.warning("batch of %d results not accepted", n)
        for ack in back.acks if back is not None else ():
            if not ack.accepted:
                log.warning("a result of the batch was not accepted: %s", ack.reason)
        return back

    def _ship(self, session: zenoh.Session, job: pbm.Job, data: bytes) -> pbm.ResultAck | None:
        """Retry until the coordinator answers: an ack (only after storing) or a refusal."""
        ack = self._ask(session, keys.result(job.run, job.job_id), data, job.job_id, pbm.ResultAck.FromString)
        if ack is not None and not ack.accepted:  # a refusal is an answer: shipping it again would change nothing
            log.warning("result of %s not accepted: %s", job.job_id, ack.reason)
        return ack

    def _ask(self, session: zenoh.Session, key: str, data: bytes, what: str, parse: Callable[[bytes], Any]) -> Any:
        """Query until the coordinator answers; None only when giving up at shutdown."""
        delay = 0.1
        attempts = 0
        while True:
            attempts += 1
            try:
                for reply in session.get(key, payload=data, timeout=60.0):
                    if reply.ok is not None:
                        return parse(payload_bytes(reply.ok))
            except Exception as exc:  # noqa: BLE001
                log.warning("shipping %s failed: %s", what, exc)
            if self.stop.is_set() and attempts >= 5:
                log.error("giving up shipping %s at shutdown; its lease will lapse", what)
                return None
            time.sleep(delay)
            delay = min(5.0, delay * 2)
