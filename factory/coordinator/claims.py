"""claim/<kind>: a worker asks for jobs of one kind (a `ClaimRequest`), the reply is a
`ClaimReply` with up to MAX_JOBS_PER_CLAIM jobs or why there are none. Served on a thread of
its own from zenoh's FIFO channel."""

from __future__ import annotations

import threading
from typing import Any

import zenoh

from factory.coordinator.common import (
    MAX_BACKENDS,
    MAX_CLAIM_BYTES,
    MAX_CLAIMANT_BYTES,
    MAX_JOBS_PER_CLAIM,
    MIN_CLAIMANT_BYTES,
    NEEDS_BACKEND,
    Fleet,
    Reject,
    RunState,
    log,
    needed_backend,
)
from factory.pipelines.base import Pipeline
from factory.queue import keys
from factory.queue.jobs import JobTable, digest
from factory.queue.session import payload_bytes, payload_len
from schemas import physim_pb2 as pbm


class ClaimService:
    """Hands jobs to live workers: first those still leased to the asker (granted in a reply it
    never received, same attempt), then queued ones in index order."""

    def __init__(self, table: JobTable, pipeline: Pipeline, run: str, *, lease_s: float, fleet: Fleet,
                 state: RunState, reject: Reject) -> None:
        self.table = table
        self.pipeline = pipeline
        self.run = run
        self.lease_s = lease_s
        self.fleet = fleet  # the live workers (kept by the liveness service)
        self.state = state
        self.reject = reject
        self._told: set[tuple[str, str]] = set()  # (worker, backend) refusals logged (once each)

    def serve(self, queryable: Any, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                query = queryable.recv()
            except Exception:  # noqa: BLE001 - closed
                return
            if stop.is_set():
                query.drop()
                return
            try:
                reply = self.claim(query)
                query.reply(keys.claim(self.run, keys.last_segment(str(query.key_expr))), reply.SerializeToString())
            except Exception as exc:  # noqa: BLE001
                self.reject("claim_error", repr(exc))
                self.state.halt_on_storage(exc)
            finally:
                query.drop()

    def claim(self, query: zenoh.Query) -> pbm.ClaimReply:
        kind = keys.last_segment(str(query.key_expr))
        size = payload_len(query)  # every payload is bounded before it is copied or parsed
        if size > MAX_CLAIM_BYTES:
            self.reject("claim_oversized", f"{size} bytes")
            return pbm.ClaimReply(reason="claim payload too large")
        data = payload_bytes(query)
        try:
            req = pbm.ClaimRequest.FromString(data)
        except Exception as exc:  # noqa: BLE001
            self.reject("claim_malformed", repr(exc))
            return pbm.ClaimReply(reason="claim payload is not a ClaimRequest")
        if not req.worker_id or not req.worker_id.isprintable() or req.kind != kind:
            self.reject("claim_malformed", f"worker_id={req.worker_id!r} kind={req.kind!r} key kind={kind!r}")
            return pbm.ClaimReply(reason="ClaimRequest needs worker_id and the kind of its key")
        if not MIN_CLAIMANT_BYTES <= len(req.claimant) <= MAX_CLAIMANT_BYTES:
            self.reject("claim_no_claimant", f"worker_id={req.worker_id!r}: a claimant secret of {len(req.claimant)} bytes")
            return pbm.ClaimReply(reason=f"ClaimRequest needs a claimant secret of {MIN_CLAIMANT_BYTES} to {MAX_CLAIMANT_BYTES} bytes")
        need = needed_backend(self.pipeline, kind)
        # (a stopped or finished run, or a worker without its token, is told so by claim_for)
        if need is not None and self.state.stopped is None and self.fleet.is_alive(req.worker_id, kind) and not self.state.run_done():
            backends = frozenset(b[:32] for b in req.render_backends[:MAX_BACKENDS])
            self.fleet.advertise(req.worker_id, backends)
            if need not in backends:
                return self._lacks(req.worker_id, need)
        return self.claim_for(req.worker_id, kind, req.max_jobs, digest(req.claimant))

    def _lacks(self, worker_id: str, backend: str) -> pbm.ClaimReply:
        """A render worker that cannot run the run's backend: no job, and why, by name."""
        if (worker_id, backend) not in self._told and len(self._told) < 10_000:
            self._told.add((worker_id, backend))
            log.warning("worker %s renders, but not with %s: the render jobs of run %s wait for a worker that does%s",
                        worker_id[:80], backend, self.run, "" if self.fleet.renders_with(backend) else
                        f" (no worker here renders with {backend})")
        return pbm.ClaimReply(reason=f"{NEEDS_BACKEND} {backend}: the render jobs of run {self.run} are drawn with {backend}, "
                                     "which this worker did not say it can run", run=self.run)

    def claim_for(self, worker_id: str, kind: str, max_jobs: int = 1, claimant: bytes = b"") -> pbm.ClaimReply:
        """Jobs for `worker_id`, each with a fresh grant token; `claimant` is the sha256 of the
        asking session's secret (only the session that claimed a job is handed it again)."""
        if self.state.stopped is not None:
            return pbm.ClaimReply(reason=f"stopped: {self.state.stopped}", run=self.run)
        if kind not in self.pipeline.kinds:  # e.g. simulate for the uniform pipeline: done once the run is
            return pbm.ClaimReply(reason="done" if self.state.run_done() else f"no {kind} jobs in run {self.run}", run=self.run)
        if not self.fleet.is_alive(worker_id, kind):
            # a worker gets jobs only once its liveliness token is seen, so its death requeues them at once
            return pbm.ClaimReply(reason="no-liveliness", run=self.run)
        if not self.fleet.bind(worker_id, claimant):
            self.reject("claim_foreign_session", f"worker_id={worker_id[:80]!r} is claimed as by another session")
            return pbm.ClaimReply(reason=f"worker id {worker_id!r} belongs to another live session: start with another --id",
                                  run=self.run)
        n = min(max(1, max_jobs), MAX_JOBS_PER_CLAIM)
        rows = self.table.redeliver(kind, worker_id, self.lease_s, n, claimant=claimant)  # granted before, never received
        if rows:
            log.info("worker %s claims again while holding %s: handed again", worker_id, ", ".join(r.job_id for r in rows))
        else:
            rows = self.table.claim_many(kind, worker_id, self.lease_s, n, claimant=claimant)
        if not rows:
            return pbm.ClaimReply(reason="done" if self.state.run_done() else "idle", run=self.run)
        self.fleet.serves(worker_id, kind)
        jobs = [pbm.Job(job_id=row.job_id, run=self.run, kind=row.kind, index=row.index, seed=row.seed,
                        attempt=row.attempts, payload=row.payload, lease_s=self.lease_s, grant_token=row.token) for row in rows]
        return pbm.ClaimReply(has_job=True, job=jobs[0], more=jobs[1:], run=self.run)
