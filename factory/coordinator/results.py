"""result/<job_id> and result/_batch: a worker's `Result` (or a `ResultBatch` of several) is
checked, its artifacts written to the MCAP store, and acknowledged only once they are fsynced
(group commit: one fsync for every result that arrived meanwhile); the ack carries the
worker's next jobs. Served on a thread of its own from zenoh's FIFO channel."""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Callable
from typing import Any

from factory.coordinator.common import MAX_JOBS_PER_CLAIM, CoordinatorStats, Reject, RunState, log
from factory.errors import DecodeError
from factory.pipelines.base import Pipeline
from factory.queue import keys
from factory.queue.jobs import DONE, FAILED, LEASED, JobTable
from factory.queue.session import payload_bytes, payload_len
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm

Asker = tuple[str, str, int, bytes]  # (worker_id, next_kind, next_max_jobs, claimant hash) of a result that asks for more


class ResultService:
    """Result intake. A prepared result is an ack (refused, duplicate, a recorded failure), a
    callable that marks the job done once its batch is durable, or, for a ResultBatch, a list
    of those."""

    def __init__(self, table: JobTable, pipeline: Pipeline, *, writer: ShardWriter, store_lock: threading.Lock,
                 stats: CoordinatorStats, state: RunState, reject: Reject,
                 next_jobs: Callable[[str, str, int, bytes], pbm.ClaimReply], max_payload_bytes: int) -> None:
        self.table = table
        self.pipeline = pipeline
        self.writer = writer
        self.store_lock = store_lock  # the writer is shared with the liveness service's /failures
        self.stats = stats
        self.state = state
        self.reject = reject
        self.next_jobs = next_jobs  # the claim service's claim_for
        self.max_payload_bytes = max_payload_bytes

    def serve(self, queryable: Any, stop: threading.Event) -> None:
        """Results in batches: one fsync covers every result that arrived meanwhile (group commit)."""
        while not stop.is_set():
            try:
                batch = [queryable.recv()]
            except Exception:  # noqa: BLE001 - closed
                return
            while len(batch) < 128:
                nxt = queryable.try_recv()
                if nxt is None:
                    break
                batch.append(nxt)
            if stop.is_set():
                for q in batch:
                    q.drop()
                return
            self.answer(batch)

    def answer(self, batch: list[Any]) -> None:
        if self.state.stopped is not None:
            for query in batch:
                try:
                    query.reply(query.key_expr, pbm.ResultAck(reason=f"coordinator stopped: {self.state.stopped}").SerializeToString())
                finally:
                    query.drop()
            return
        prepared: list[tuple[Any, Any, Asker | None]] = []
        in_batch: set[str] = set()
        wrote = False
        for query in batch:
            askers: list[Asker] = []
            try:
                job_key = keys.last_segment(str(query.key_expr))
                size = payload_len(query)
                if size > self.max_payload_bytes:
                    self.reject("result_oversized", f"{size} bytes for {job_key}")
                    p: Any = pbm.ResultAck(reason=f"result larger than {self.max_payload_bytes} bytes")
                elif job_key == keys.RESULT_BATCH:
                    p = self.prepare_batch(payload_bytes(query), in_batch, askers)
                else:
                    p = self.prepare_result(job_key, payload_bytes(query), in_batch, askers)
                wrote |= (callable(p) or isinstance(p, list)) and self.writer.dirty
                prepared.append((query, p, askers[-1] if askers else None))
            except Exception as exc:  # noqa: BLE001
                self.reject("result_error", repr(exc))
                self.state.halt_on_storage(exc)
                log.exception("result handling failed")
                prepared.append((query, pbm.ResultAck(reason=f"coordinator error: {exc}"), None))
        if wrote:
            try:
                with self.store_lock:
                    self.writer.commit()  # fsynced before the table says done and before any ack
            except OSError as exc:
                self.state.halt(f"the store failed: {exc}")
        for query, p, asker in prepared:
            try:
                if self.state.stopped is not None and not isinstance(p, list):  # nothing of this batch is known durable
                    p = pbm.ResultAck(reason=f"coordinator stopped: {self.state.stopped}")
                if isinstance(p, list):  # a ResultBatch: one ack per result, the next jobs once
                    back = pbm.ResultBatchAck(acks=[self.finish(q) for q in p])
                    nxt = self.next_claim(asker, back.acks[-1]) if back.acks else None
                    if nxt is not None:
                        back.next.CopyFrom(nxt)
                    query.reply(query.key_expr, back.SerializeToString())
                    continue
                ack = self.finish(p)
                nxt = self.next_claim(asker, ack)
                if nxt is not None:
                    ack.next.CopyFrom(nxt)
                query.reply(query.key_expr, ack.SerializeToString())
            except Exception as exc:  # noqa: BLE001
                self.reject("result_error", repr(exc))
                self.state.halt_on_storage(exc)
            finally:
                query.drop()

    def finish(self, p: Any) -> pbm.ResultAck:
        """The ack of a prepared result, once its batch is durable (marks the job done)."""
        if self.state.stopped is not None:
            return pbm.ResultAck(reason=f"coordinator stopped: {self.state.stopped}")
        try:
            return p() if callable(p) else p  # type: ignore[no-any-return]
        except (OSError, sqlite3.OperationalError) as exc:
            self.state.halt(f"the job table failed: {exc}")
            return pbm.ResultAck(reason=f"coordinator stopped: {self.state.stopped}")

    def next_claim(self, asker: Asker | None, ack: pbm.ResultAck) -> pbm.ClaimReply | None:
        """The next job(s), handed in the same round trip, when the worker asked for them."""
        if ack.accepted and asker is not None and asker[1]:
            return self.next_jobs(*asker)
        return None

    def prepare_batch(self, data: bytes, in_batch: set[str], askers: list[Asker]) -> Any:
        """Each result of a ResultBatch prepared as if it came alone (same checks, same store)."""
        try:
            batch = pbm.ResultBatch.FromString(data)
        except Exception as exc:  # noqa: BLE001
            self.reject("result_malformed", f"batch: {exc!r}")
            return pbm.ResultAck(reason="payload is not a ResultBatch")
        if not batch.results or len(batch.results) > MAX_JOBS_PER_CLAIM:
            self.reject("result_malformed", f"batch of {len(batch.results)} results")
            return pbm.ResultAck(reason=f"a ResultBatch holds 1 to {MAX_JOBS_PER_CLAIM} results")
        out = []
        for r in batch.results:  # one result's failure refuses that result only: the others stay atomic
            try:
                out.append(self.prepare_result(r.job_id, r.SerializeToString(), in_batch, askers))
            except (OSError, sqlite3.OperationalError):
                raise  # the store failed: the whole batch is refused and the coordinator stops
            except Exception as exc:  # noqa: BLE001
                self.reject("result_error", f"{r.job_id[:80]}: {exc!r}")
                log.exception("result %s of a batch failed", r.job_id[:80])
                out.append(pbm.ResultAck(reason=f"coordinator error: {exc}"))
        return out

    def prepare_result(self, key_job_id: str, data: bytes, in_batch: set[str], askers: list[Asker] | None = None) -> Any:
        """Validate and write a result's messages (not yet durable). Returns an ack, or a
        callable that marks the job done once the batch is fsynced and returns the ack."""
        if len(data) > self.max_payload_bytes:
            self.reject("result_oversized", f"{len(data)} bytes for {key_job_id}")
            return pbm.ResultAck(reason=f"result larger than {self.max_payload_bytes} bytes")
        try:
            res = pbm.Result.FromString(data)
        except Exception as exc:  # noqa: BLE001
            self.reject("result_malformed", f"{key_job_id}: {exc!r}")
            return pbm.ResultAck(reason="payload is not a Result")
        if res.job_id != key_job_id or not res.worker_id:
            self.reject("result_malformed", f"job_id {res.job_id!r} on key {key_job_id!r}, worker {res.worker_id!r}")
            return pbm.ResultAck(reason="Result.job_id must match the key and name its worker")
        row = self.table.get(res.job_id)
        if row is None:
            self.reject("result_unknown_job", res.job_id)
            return pbm.ResultAck(reason="unknown job")
        if res.status not in pbm.Result.Status.values():
            self.reject("result_malformed", f"{res.job_id}: unknown status {res.status} from {res.worker_id!r}")
            return pbm.ResultAck(reason=f"unknown Result.status {res.status}")
        # Only the token of a claim reply that granted this attempt to this worker speaks for it:
        # a worker id and an attempt number are known to every peer and prove nothing.
        if not self.table.granted(row.job_id, res.worker_id, res.attempt, res.grant_token):
            self.reject("result_bad_token", f"{res.job_id}: {pbm.Result.Status.Name(res.status)} from {res.worker_id[:80]!r} "
                        f"attempt {res.attempt} without the token of its grant")
            return pbm.ResultAck(reason="no grant of this attempt to this worker has this token")
        if askers is not None:  # the next jobs go to the session that claimed this one
            askers.append((res.worker_id, res.next_kind, res.next_max_jobs, self.table.claimant(row.job_id, res.attempt)))
        if row.state == DONE or res.job_id in in_batch:
            return pbm.ResultAck(accepted=True, duplicate=True, reason="already done")
        if row.state == FAILED:
            return pbm.ResultAck(accepted=False, reason="job already failed")
        holder = row.state == LEASED and row.worker == res.worker_id and row.attempts == res.attempt
        if res.status == pbm.Result.RELEASE:  # never started: queued again, not an attempt
            if not holder or not self.table.release(row.job_id, res.attempt):
                self.reject("result_not_holder", f"{res.job_id}: RELEASE of attempt {res.attempt}, not the current lease")
                return pbm.ResultAck(reason="only the current lease holder may release a job")
            self.stats.released += 1
            return pbm.ResultAck(accepted=True, reason="released")
        if res.status != pbm.Result.OK:
            if not holder:  # a stale error (of a lapsed grant) must not fail or requeue the job under its holder
                self.reject("result_not_holder", f"{res.job_id}: {pbm.Result.Status.Name(res.status)} from {res.worker_id!r} "
                            f"attempt {res.attempt}; the lease is {row.worker!r}'s attempt {row.attempts} ({row.state})")
                return pbm.ResultAck(reason="only the current lease holder may report a failure")
            return self.record_failure(row, res)
        # an OK result of a lapsed grant is still the job's first completed result: kept
        try:
            accepted = self.pipeline.accept(row, res.payload)
        except DecodeError as exc:
            self.reject("result_malformed", str(exc))
            if not holder:  # a stale worker's bad output costs the holder's attempt nothing
                return pbm.ResultAck(reason=f"malformed output: {exc}")
            res.status, res.error = pbm.Result.ERROR, f"malformed result from {res.worker_id}: {exc}"
            self.record_failure(row, res)
            return pbm.ResultAck(reason=f"malformed output: {exc}")
        prov = pbm.Provenance(job_id=row.job_id, kind=row.kind, index=row.index, attempt=res.attempt,
                              worker_id=res.worker_id, seed=row.seed, duration_s=res.duration_s)
        if accepted.topics or accepted.attachments:  # a job without artifacts (no-op) is only in the job table
            with self.store_lock:
                for topic, msg in accepted.topics:
                    self.writer.write(topic, msg, accepted.log_time_ns)
                for name, media_type, blob in accepted.attachments:
                    self.writer.attach(name, media_type, blob, accepted.log_time_ns)
                self.writer.write("/provenance", prov, accepted.log_time_ns)
        in_batch.add(row.job_id)

        def finalize() -> pbm.ResultAck:
            with self.state.stage_lock:  # no claim may see the run as done between these two
                self.table.complete(row.job_id, accepted.followups)
                later = self.pipeline.stage_jobs(self.table)
                if later:
                    self.table.add(later)
            if accepted.images:
                now = time.time()
                self.stats.images += accepted.images
                self.stats.first_image_s = self.stats.first_image_s or now
                self.stats.last_image_s = now
            return pbm.ResultAck(accepted=True)

        return finalize

    def record_failure(self, row: Any, res: pbm.Result) -> pbm.ResultAck:
        fatal = res.status == pbm.Result.FATAL
        delay = res.retry_delay_s if res.status == pbm.Result.RETRY and res.retry_delay_s > 0 else None
        error = res.error or "handler failed without a message"
        state = self.table.fail_attempt(row.job_id, error, fatal=fatal, delay_s=delay)
        if state == FAILED:
            failure = pbm.JobFailure(job_id=row.job_id, kind=row.kind, index=row.index, attempts=row.attempts, error=error)
            with self.store_lock:
                self.writer.write("/failures", failure, int(time.time_ns()))
                self.writer.commit()
            log.error("job %s failed after %d attempts: %s", row.job_id, row.attempts, error.splitlines()[-1] if error else "")
        return pbm.ResultAck(accepted=True, reason=state)
