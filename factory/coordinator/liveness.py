"""Leases and liveliness: lease/<job_id> heartbeats extend the holder's lease, a worker's
liveliness token alive/<kind>/<worker> going away requeues its jobs of that kind at once, and
the reaper (a thread of its own) requeues lapsed leases and publishes progress events."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from factory.coordinator.common import MAX_LEASE_BYTES, CoordinatorStats, Fleet, Reject, RunState, log
from factory.queue import keys
from factory.queue.jobs import FAILED, JobTable
from factory.queue.session import payload_bytes, payload_len
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm

REAPER_MAX_FAILURES = 20  # reaper rounds in a row (5 s at the default pace) that fail before the coordinator halts


class LivenessService:
    """Keeps the fleet (the live workers and their kinds) current, which the claim and status
    services read; writes a /failures record for a job a lapse or loss failed."""

    def __init__(self, table: JobTable, *, lease_s: float, fleet: Fleet, stats: CoordinatorStats, state: RunState,
                 writer: ShardWriter, store_lock: threading.Lock, reject: Reject) -> None:
        self.table = table
        self.lease_s = lease_s
        self.fleet = fleet
        self.stats = stats
        self.state = state
        self.writer = writer
        self.store_lock = store_lock
        self.reject = reject

    def on_lease(self, sample: zenoh.Sample) -> None:
        size = payload_len(sample)
        if size > MAX_LEASE_BYTES:
            self.reject("lease_oversized", f"{size} bytes on {sample.key_expr}")
            return
        data = payload_bytes(sample)
        try:
            lease = pbm.Lease.FromString(data)
        except Exception as exc:  # noqa: BLE001
            self.reject("lease_malformed", repr(exc))
            return
        if lease.job_id != keys.last_segment(str(sample.key_expr)):
            self.reject("lease_malformed", f"lease for {lease.job_id!r} on {sample.key_expr}")
            return
        # only the grant's own token extends it: a worker id and an attempt number prove nothing
        why = self.table.renew(lease.job_id, lease.worker_id, self.lease_s, attempt=lease.attempt, token=lease.grant_token)
        if why != "ok":  # "stale": a renewal that crossed its result or a requeue (honest workers send those too)
            self.reject(f"lease_{why}", f"{lease.job_id[:80]} attempt {lease.attempt} from {lease.worker_id[:80]!r}")

    def on_alive(self, sample: zenoh.Sample) -> None:
        """Liveliness per (worker, kind): a DELETE requeues only that worker's jobs of that kind.
        zenoh sends the DELETE only when the last token under the key is gone, so a peer that
        declares and drops a live worker's own key cannot release its jobs, and one that drops
        a key of another kind touches none of them."""
        parts = str(sample.key_expr).split("/")
        kind, worker = parts[-2], parts[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            self.fleet.down(worker, kind)
            requeued = self.table.requeue_worker(worker, kind)
            if requeued:
                log.warning("worker %s left (%s); requeued %s", worker, kind, ", ".join(requeued))
                self.record_failed(requeued)
        else:
            self.fleet.up(worker, kind)

    def reap(self, stop: threading.Event, events: Any, status: Callable[[], dict[str, Any]], every_s: float = 0.25) -> None:
        """Every `every_s`: requeue lapsed leases, publish the status on events/progress. A failing
        round is logged and counted (`reaper_errors` in status) and the next one tried; after
        REAPER_MAX_FAILURES failed rounds in a row the coordinator halts, the reason in status
        (leases that are never requeued would stop the run without a word)."""
        failed_rounds = 0
        while not stop.wait(every_s):
            ok = True
            for what, step in (("requeue", self.requeue_lapsed), ("progress", lambda: events.put(json.dumps(status())))):
                try:
                    step()
                except Exception as exc:  # noqa: BLE001
                    if stop.is_set():  # the session is closing
                        return
                    ok = False
                    self.stats.reaper_errors += 1
                    log.exception("lease reaper: %s failed: %s", what, exc)
                    if failed_rounds + 1 >= REAPER_MAX_FAILURES:
                        self.state.halt(f"the lease reaper failed {failed_rounds + 1} rounds in a row: {what}: {exc!r}")
            failed_rounds = 0 if ok else failed_rounds + 1

    def requeue_lapsed(self, now: float | None = None) -> list[str]:
        expired = self.table.requeue_expired(now)
        if expired:
            log.warning("leases lapsed: %s", ", ".join(expired))
            self.record_failed(expired)
        return expired

    def record_failed(self, job_ids: list[str]) -> None:
        """A /failures record for each of these jobs that has now failed for good (a lapsed lease or
        a lost worker on its last attempt), as for a handler's error: `inspect` shows them all."""
        rows = [r for r in (self.table.get(j) for j in job_ids) if r is not None and r.state == FAILED]
        if not rows:
            return
        with self.store_lock:  # one commit (one fsync) for them all: a cancel may fail many
            for row in rows:
                failure = pbm.JobFailure(job_id=row.job_id, kind=row.kind, index=row.index, attempts=row.attempts,
                                         error=row.error or "")
                self.writer.write("/failures", failure, int(time.time_ns()))
            self.writer.commit()
        for row in rows[:20]:
            log.error("job %s failed after %d attempts: %s", row.job_id, row.attempts, row.error)
        if len(rows) > 20:
            log.error("... and %d more jobs failed: %s", len(rows) - 20, rows[-1].error)
