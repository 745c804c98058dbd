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

from factory.coordinator.common import MAX_LEASE_BYTES, Reject, log
from factory.queue import keys
from factory.queue.jobs import FAILED, JobTable
from factory.queue.session import payload_bytes, payload_len
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm


class LivenessService:
    """Keeps `alive` (worker, kind) and `workers` (worker -> kinds) current, which the claim
    and status services read; writes a /failures record for a job a lapse or loss failed."""

    def __init__(self, table: JobTable, *, lease_s: float, alive: set[tuple[str, str]], workers: dict[str, set[str]],
                 writer: ShardWriter, store_lock: threading.Lock, reject: Reject) -> None:
        self.table = table
        self.lease_s = lease_s
        self.alive = alive
        self.workers = workers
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
        self.table.renew(lease.job_id, lease.worker_id, self.lease_s)

    def on_alive(self, sample: zenoh.Sample) -> None:
        """Liveliness per (worker, kind): a DELETE requeues only that worker's jobs of that kind.
        zenoh sends the DELETE only when the last token under the key is gone, so a peer that
        declares and drops a live worker's own key cannot release its jobs, and one that drops
        a key of another kind touches none of them."""
        parts = str(sample.key_expr).split("/")
        kind, worker = parts[-2], parts[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            self.alive.discard((worker, kind))
            kinds = self.workers.get(worker, set())
            kinds.discard(kind)
            if not kinds:
                self.workers.pop(worker, None)
            requeued = self.table.requeue_worker(worker, kind)
            if requeued:
                log.warning("worker %s left (%s); requeued %s", worker, kind, ", ".join(requeued))
                self.record_failed(requeued)
        else:
            self.alive.add((worker, kind))
            self.workers.setdefault(worker, set()).add(kind)

    def reap(self, stop: threading.Event, events: Any, status: Callable[[], dict[str, Any]]) -> None:
        """Every 0.25 s: requeue lapsed leases, publish the status on events/progress."""
        while not stop.wait(0.25):
            self.requeue_lapsed()
            try:
                events.put(json.dumps(status()))
            except Exception:  # noqa: BLE001 - session closing
                return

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
