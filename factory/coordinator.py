"""The coordinator: job table + zenoh endpoints + MCAP store, wired together."""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from factory import __version__
from factory.config import SceneConfig
from factory.errors import ConfigError, DecodeError
from factory.jobs.table import DONE, FAILED, LEASED, JobTable
from factory.pipeline import SIMULATE, GeneratePipeline
from factory.store.reader import is_complete, iter_messages, recover_shard, shards
from factory.store.writer import ShardWriter
from factory.transport import keys
from factory.transport.assets import AssetService, asset_key
from factory.transport.refusals import read_counts
from factory.transport.session import make_config, payload_bytes, payload_len
from schemas import physim_pb2 as pbm

log = logging.getLogger(__name__)

MAX_PAYLOAD_BYTES = 256 * 1024 * 1024
MAX_CLAIM_BYTES = 4096
MAX_LEASE_BYTES = 1024
MAX_JOBS_PER_CLAIM = 64  # jobs one claim (or one ResultBatch) may carry


@dataclass
class CoordinatorStats:
    rejected: Counter[str] = field(default_factory=Counter)
    images: int = 0
    started_s: float = field(default_factory=time.time)
    first_image_s: float | None = None
    last_image_s: float | None = None
    recovered_messages: int = 0
    reconciled_jobs: int = 0
    assets_served: int = 0
    asset_bytes: int = 0


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"physim-factory": __version__}
    for pkg in ("pybullet", "eclipse-zenoh", "mcap", "numpy", "trimesh", "protobuf"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


class Coordinator:
    def __init__(self, cfg: SceneConfig, out: Path, *, listen: list[str], mode: str = "router", lease_s: float = 10.0,
                 max_attempts: int = 3, backoff_base_s: float = 0.5, shard_bytes: int = 256 * 1024 * 1024,
                 max_payload_bytes: int = MAX_PAYLOAD_BYTES, pipeline: Any = None, zenoh_config: str | None = None,
                 train_args_json: str | None = None, serve_runs: dict[str, Path] | None = None,
                 connect: list[str] | None = None, refusals_file: Path | None = None) -> None:
        self.cfg = cfg
        self.refusals_file = refusals_file  # transport refusals counted from zenoh's log (factory.transport.refusals)
        self.run = cfg.name
        self.folder = Path(out) / self.run
        self.folder.mkdir(parents=True, exist_ok=True)
        self.listen, self.mode = listen, mode
        self.connect = list(connect or [])  # join an existing zenoh router (its workers reach us through it)
        self.lease_s = lease_s
        self.max_payload_bytes = max_payload_bytes
        self.stats = CoordinatorStats()
        self.pipeline = pipeline or GeneratePipeline(cfg, train_args_json)
        self.serve_runs = {n: Path(f) for n, f in (serve_runs or {}).items()}  # other runs read through our store API
        for name, folder in self.serve_runs.items():
            if name == self.run or not folder.is_dir():
                raise ConfigError(str(folder), "serve_runs", f"run {name!r} must be another run's existing folder")
        self.zenoh_config = zenoh_config
        pipe_cfg = getattr(self.pipeline, "cfg", None)
        self.assets = AssetService(cfg, *([pipe_cfg] if pipe_cfg is not None and pipe_cfg is not cfg else []))
        self.table = JobTable(self.folder / "jobs.sqlite", max_attempts=max_attempts, backoff_base_s=backoff_base_s)
        self._check_same_config()
        self.workers: dict[str, set[str]] = {}  # worker id -> kinds
        self._alive: set[tuple[str, str]] = set()  # (worker, kind) whose liveliness token is up
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._store_queues: list[tuple[str, Any, Any]] = []  # (run, queryable, serve) of store reads
        self._store_lock = threading.Lock()
        self.stopped: str | None = None  # why this coordinator stopped serving (the store failed)
        self._stage_lock = threading.Lock()
        self._recover_store()
        self.writer = ShardWriter(self.folder, metadata=self._metadata(), max_bytes=shard_bytes)
        self.table.add(self.pipeline.initial_jobs())
        self.table.add(self.pipeline.stage_jobs(self.table))  # a restart after the last render
        self.session: zenoh.Session | None = None
        self._decls: list[Any] = []

    # ---------------------------------------------------------------- set-up and recovery
    def _check_same_config(self) -> None:
        stored = self.table.get_meta("config_json")

        def essence(text: str) -> dict[str, Any]:  # where the file lives does not change the run
            d = json.loads(text)
            d.pop("source", None)
            return d

        generator = self.pipeline.generator
        spec = json.dumps(self.pipeline.restart_spec(), sort_keys=True)
        stored_spec = self.table.get_meta("pipeline_json")
        if stored is not None and stored_spec is not None and stored_spec != spec:
            raise ConfigError(str(self.folder / "jobs.sqlite"), "pipeline",
                              f"this run was started as {stored_spec}, not {spec}; continue it with "
                              f"`factory coordinator --resume {self.folder} --listen ...`")
        if stored_spec is None:
            self.table.set_meta("pipeline_json", spec)
        if stored is None:
            self.table.set_meta("config_json", self.pipeline.config_json)
            self.table.set_meta("generator", generator)
        elif essence(stored) != essence(self.pipeline.config_json) or (self.table.get_meta("generator") or "generate") != generator:
            raise ConfigError(str(self.folder / "jobs.sqlite"), "config",
                              "this run folder was started with a different configuration; use another --out or run name")

    def _metadata(self) -> dict[str, dict[str, str]]:
        return {
            "physim.config": {"config_json": self.pipeline.config_json, "source": self.cfg.source},
            "physim.run": {"run": self.run, "seed": str(self.cfg.seed), "num_scenes": str(self.cfg.num_scenes),
                           "class_names": json.dumps(self.cfg.class_names), "source": self.pipeline.source,
                           "generator": self.pipeline.generator},
            "physim.versions": _versions(),
        }

    def _recover_store(self) -> None:
        """Repair shards cut short by a crash; mark jobs whose artifacts are stored as done."""
        for path in shards(self.folder):
            if not is_complete(path):
                kept = recover_shard(path)
                self.stats.recovered_messages += kept
                log.warning("recovered %s: %d messages kept", path.name, kept)
        stored: dict[str, pbm.SceneState] = {}
        done_ids: set[str] = set()
        for m in iter_messages(self.folder, {"/provenance", "/scene_state"}):
            if m.topic == "/provenance":
                done_ids.add(m.message.job_id)
            else:
                stored[f"{SIMULATE}-{m.message.scene_index:06d}"] = m.message
        for jid in sorted(done_ids):
            row = self.table.get(jid)
            if row is None or row.state == DONE:
                continue
            followups = self.pipeline.scene_followups(stored[jid]) if row.kind == SIMULATE and jid in stored else []
            self.table.complete(jid, followups)
            self.stats.reconciled_jobs += 1
        released = self.table.release_all_leases()
        if released:
            log.warning("requeued %d jobs leased before the restart", released)

    # ---------------------------------------------------------------- zenoh
    def start(self) -> Coordinator:
        self.session = zenoh.open(make_config(mode=self.mode, listen=self.listen, connect=self.connect, config_file=self.zenoh_config))
        s, run = self.session, self.run
        # Served by our own threads from zenoh's FIFO channels (blocking recv is the fastest path).
        self._claims = s.declare_queryable(keys.claim(run, "*"))
        self._results = s.declare_queryable(keys.result(run, "*"))
        self._decls += [self._claims, self._results]
        self._decls.append(s.declare_subscriber(keys.lease(run, "*"), self._guard("lease", self._on_lease)))
        self._decls.append(s.liveliness().declare_subscriber(keys.alive(run, "*", "*"), self._guard("alive", self._on_alive), history=True))
        self._decls.append(s.declare_queryable(keys.status(run), self._guard("status", self._on_status)))
        # Store reads (a whole scene's images per request) run on threads of their own, one per
        # served run, so a slow read never holds a zenoh thread that claims and leases need.
        readers = [(run, self._on_store_read)] + [(name, self._store_reader(folder)) for name, folder in self.serve_runs.items()]
        for name, serve in readers:
            q = s.declare_queryable(keys.store_read(name, "**"))
            self._decls.append(q)
            self._store_queues.append((name, q, self._guard("store", serve)))
        # assets (meshes, textures, collision files) by sha256, on a thread of their own
        self._assets_q = s.declare_queryable(asset_key(run, "*"))
        self._decls.append(self._assets_q)
        self._store_queues.append((f"{run}-assets", self._assets_q, self._guard("asset", self._on_asset)))
        self._events = s.declare_publisher(keys.events(run, "progress"))
        targets = [("claims", self._serve_claims, ()), ("results", self._serve_results, ()), ("reaper", self._reap, ())]
        targets += [(f"store-{name}", self._serve_store, (q, serve)) for name, q, serve in self._store_queues]
        for name, target, args in targets:
            t = threading.Thread(target=target, args=args, name=f"coordinator-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def _serve_store(self, queryable: Any, serve: Any) -> None:
        while not self._stop.is_set():
            try:
                query = queryable.recv()
            except Exception:  # noqa: BLE001 - closed
                return
            try:
                if not self._stop.is_set():
                    serve(query)
            finally:
                query.drop()

    def _guard(self, what: str, fn: Any) -> Any:
        """zenoh swallows exceptions raised in callbacks: log and count them instead."""
        def wrapped(arg: Any) -> None:
            try:
                fn(arg)
            except Exception as exc:  # noqa: BLE001
                self.stats.rejected[f"{what}_error"] += 1
                log.exception("error in %s callback: %s", what, exc)
        return wrapped

    def _reject(self, reason: str, detail: str) -> None:
        self.stats.rejected[reason] += 1
        log.warning("rejected (%s): %s", reason, detail)

    def _serve_claims(self) -> None:
        while not self._stop.is_set():
            try:
                query = self._claims.recv()
            except Exception:  # noqa: BLE001 - closed
                return
            if self._stop.is_set():
                query.drop()
                return
            try:
                reply = self._claim(query)
                query.reply(query.key_expr, reply.SerializeToString())
            except Exception as exc:  # noqa: BLE001
                self._reject("claim_error", repr(exc))
                self._halt_on_storage(exc)
            finally:
                query.drop()

    def _claim(self, query: zenoh.Query) -> pbm.ClaimReply:
        kind = keys.last_segment(str(query.key_expr))
        size = payload_len(query)  # every payload is bounded before it is copied or parsed
        if size > MAX_CLAIM_BYTES:
            self._reject("claim_oversized", f"{size} bytes")
            return pbm.ClaimReply(reason="claim payload too large")
        data = payload_bytes(query)
        try:
            req = pbm.ClaimRequest.FromString(data)
        except Exception as exc:  # noqa: BLE001
            self._reject("claim_malformed", repr(exc))
            return pbm.ClaimReply(reason="claim payload is not a ClaimRequest")
        if not req.worker_id or not req.worker_id.isprintable() or req.kind != kind:
            self._reject("claim_malformed", f"worker_id={req.worker_id!r} kind={req.kind!r} key kind={kind!r}")
            return pbm.ClaimReply(reason="ClaimRequest needs worker_id and the kind of its key")
        return self._claim_for(req.worker_id, kind, req.max_jobs)

    def _run_done(self) -> bool:
        with self._stage_lock:
            return self.table.unfinished() == 0

    def _claim_for(self, worker_id: str, kind: str, max_jobs: int = 1) -> pbm.ClaimReply:
        if self.stopped is not None:
            return pbm.ClaimReply(reason=f"stopped: {self.stopped}", run=self.run)
        if kind not in self.pipeline.kinds:  # e.g. simulate for the uniform pipeline: done once the run is
            return pbm.ClaimReply(reason="done" if self._run_done() else f"no {kind} jobs in run {self.run}", run=self.run)
        if (worker_id, kind) not in self._alive:
            # a worker gets jobs only once its liveliness token is seen, so its death requeues them at once
            return pbm.ClaimReply(reason="no-liveliness", run=self.run)
        n = min(max(1, max_jobs), MAX_JOBS_PER_CLAIM)
        rows = self.table.redeliver(kind, worker_id, self.lease_s, n)  # granted before, never received
        if rows:
            log.info("worker %s claims again while holding %s: handed again", worker_id, ", ".join(r.job_id for r in rows))
        else:
            rows = self.table.claim_many(kind, worker_id, self.lease_s, n)
        if not rows:
            return pbm.ClaimReply(reason="done" if self._run_done() else "idle", run=self.run)
        self.workers.setdefault(worker_id, set()).add(kind)
        jobs = [pbm.Job(job_id=row.job_id, run=self.run, kind=row.kind, index=row.index, seed=row.seed,
                        attempt=row.attempts, payload=row.payload, lease_s=self.lease_s) for row in rows]
        return pbm.ClaimReply(has_job=True, job=jobs[0], more=jobs[1:], run=self.run)

    def _serve_results(self) -> None:
        """Results in batches: one fsync covers every result that arrived meanwhile (group commit)."""
        while not self._stop.is_set():
            try:
                batch = [self._results.recv()]
            except Exception:  # noqa: BLE001 - closed
                return
            while len(batch) < 128:
                nxt = self._results.try_recv()
                if nxt is None:
                    break
                batch.append(nxt)
            if self._stop.is_set():
                for q in batch:
                    q.drop()
                return
            self._answer_results(batch)

    def _halt(self, why: str) -> None:
        """The store cannot take results (disk full, I/O error): stop handing out jobs and
        accepting results, say why in status; a restart recovers what is durable."""
        if self.stopped is None:
            self.stopped = why
            log.error("coordinator stopped: %s", why)

    def _halt_on_storage(self, exc: BaseException) -> None:
        if isinstance(exc, (OSError, sqlite3.OperationalError)):
            self._halt(f"the store failed: {exc}")

    def _answer_results(self, batch: list[Any]) -> None:
        if self.stopped is not None:
            for query in batch:
                try:
                    query.reply(query.key_expr, pbm.ResultAck(reason=f"coordinator stopped: {self.stopped}").SerializeToString())
                finally:
                    query.drop()
            return
        prepared: list[tuple[Any, Any, tuple[str, str] | None]] = []
        in_batch: set[str] = set()
        wrote = False
        for query in batch:
            askers: list[tuple[str, str, int]] = []
            try:
                job_key = keys.last_segment(str(query.key_expr))
                size = payload_len(query)
                if size > self.max_payload_bytes:
                    self._reject("result_oversized", f"{size} bytes for {job_key}")
                    p: Any = pbm.ResultAck(reason=f"result larger than {self.max_payload_bytes} bytes")
                elif job_key == keys.RESULT_BATCH:
                    p = self._prepare_batch(payload_bytes(query), in_batch, askers)
                else:
                    p = self._prepare_result(job_key, payload_bytes(query), in_batch, askers)
                wrote |= (callable(p) or isinstance(p, list)) and self.writer.dirty
                prepared.append((query, p, askers[-1] if askers else None))
            except Exception as exc:  # noqa: BLE001
                self._reject("result_error", repr(exc))
                self._halt_on_storage(exc)
                log.exception("result handling failed")
                prepared.append((query, pbm.ResultAck(reason=f"coordinator error: {exc}"), None))
        if wrote:
            try:
                with self._store_lock:
                    self.writer.commit()  # fsynced before the table says done and before any ack
            except OSError as exc:
                self._halt(f"the store failed: {exc}")
        for query, p, asker in prepared:
            try:
                if self.stopped is not None and not isinstance(p, list):  # nothing of this batch is known durable
                    p = pbm.ResultAck(reason=f"coordinator stopped: {self.stopped}")
                if isinstance(p, list):  # a ResultBatch: one ack per result, the next jobs once
                    back = pbm.ResultBatchAck(acks=[self._finish(q) for q in p])
                    nxt = self._next_claim(asker, back.acks[-1]) if back.acks else None
                    if nxt is not None:
                        back.next.CopyFrom(nxt)
                    query.reply(query.key_expr, back.SerializeToString())
                    continue
                ack = self._finish(p)
                nxt = self._next_claim(asker, ack)
                if nxt is not None:
                    ack.next.CopyFrom(nxt)
                query.reply(query.key_expr, ack.SerializeToString())
            except Exception as exc:  # noqa: BLE001
                self._reject("result_error", repr(exc))
                self._halt_on_storage(exc)
            finally:
                query.drop()

    def _finish(self, p: Any) -> pbm.ResultAck:
        """The ack of a prepared result, once its batch is durable (marks the job done)."""
        if self.stopped is not None:
            return pbm.ResultAck(reason=f"coordinator stopped: {self.stopped}")
        try:
            return p() if callable(p) else p  # type: ignore[no-any-return]
        except (OSError, sqlite3.OperationalError) as exc:
            self._halt(f"the job table failed: {exc}")
            return pbm.ResultAck(reason=f"coordinator stopped: {self.stopped}")

    def _next_claim(self, asker: tuple[str, str, int] | None, ack: pbm.ResultAck) -> pbm.ClaimReply | None:
        """The next job(s), handed in the same round trip, when the worker asked for them."""
        if ack.accepted and asker is not None and asker[1]:
            return self._claim_for(*asker)
        return None

    def _prepare_batch(self, data: bytes, in_batch: set[str], askers: list[tuple[str, str, int]]) -> Any:
        """Each result of a ResultBatch prepared as if it came alone (same checks, same store)."""
        try:
            batch = pbm.ResultBatch.FromString(data)
        except Exception as exc:  # noqa: BLE001
            self._reject("result_malformed", f"batch: {exc!r}")
            return pbm.ResultAck(reason="payload is not a ResultBatch")
        if not batch.results or len(batch.results) > MAX_JOBS_PER_CLAIM:
            self._reject("result_malformed", f"batch of {len(batch.results)} results")
            return pbm.ResultAck(reason=f"a ResultBatch holds 1 to {MAX_JOBS_PER_CLAIM} results")
        return [self._prepare_result(r.job_id, r.SerializeToString(), in_batch, askers) for r in batch.results]

    def _prepare_result(self, key_job_id: str, data: bytes, in_batch: set[str],
                        askers: list[tuple[str, str]] | None = None) -> Any:
        """Validate and write a result's messages (not yet durable). Returns an ack, or a
        callable that marks the job done once the batch is fsynced and returns the ack."""
        if len(data) > self.max_payload_bytes:
            self._reject("result_oversized", f"{len(data)} bytes for {key_job_id}")
            return pbm.ResultAck(reason=f"result larger than {self.max_payload_bytes} bytes")
        try:
            res = pbm.Result.FromString(data)
        except Exception as exc:  # noqa: BLE001
            self._reject("result_malformed", f"{key_job_id}: {exc!r}")
            return pbm.ResultAck(reason="payload is not a Result")
        if res.job_id != key_job_id or not res.worker_id:
            self._reject("result_malformed", f"job_id {res.job_id!r} on key {key_job_id!r}, worker {res.worker_id!r}")
            return pbm.ResultAck(reason="Result.job_id must match the key and name its worker")
        if askers is not None:
            askers.append((res.worker_id, res.next_kind, res.next_max_jobs))
        row = self.table.get(res.job_id)
        if row is None:
            self._reject("result_unknown_job", res.job_id)
            return pbm.ResultAck(reason="unknown job")
        if row.state == DONE or res.job_id in in_batch:
            return pbm.ResultAck(accepted=True, duplicate=True, reason="already done")
        if row.state == FAILED:
            return pbm.ResultAck(accepted=False, reason="job already failed")
        holder = row.state == LEASED and row.worker == res.worker_id and row.attempts == res.attempt
        if res.status != pbm.Result.OK:
            if not holder:  # a stale or foreign error must not fail or requeue the job under its holder
                self._reject("result_not_holder", f"{res.job_id}: {pbm.Result.Status.Name(res.status)} from {res.worker_id!r} "
                             f"attempt {res.attempt}; the lease is {row.worker!r}'s attempt {row.attempts} ({row.state})")
                return pbm.ResultAck(reason="only the current lease holder may report a failure")
            return self._record_failure(row, res)
        if not holder and not self.table.granted(row.job_id, res.worker_id, res.attempt):
            self._reject("result_not_holder", f"{res.job_id}: OK from {res.worker_id!r} attempt {res.attempt}, never granted")
            return pbm.ResultAck(reason="this worker was never granted this attempt")
        try:
            accepted = self.pipeline.accept(row, res.payload)
        except DecodeError as exc:
            self._reject("result_malformed", str(exc))
            self.table.fail_attempt(row.job_id, f"malformed result from {res.worker_id}: {exc}")
            return pbm.ResultAck(reason=f"malformed output: {exc}")
        prov = pbm.Provenance(job_id=row.job_id, kind=row.kind, index=row.index, attempt=res.attempt,
                              worker_id=res.worker_id, seed=row.seed, duration_s=res.duration_s)
        if accepted.topics or accepted.attachments:  # a job without artifacts (no-op) is only in the job table
            with self._store_lock:
                for topic, msg in accepted.topics:
                    self.writer.write(topic, msg, accepted.log_time_ns)
                for name, media_type, blob in accepted.attachments:
                    self.writer.attach(name, media_type, blob)
                self.writer.write("/provenance", prov, accepted.log_time_ns)
        in_batch.add(row.job_id)

        def finalize() -> pbm.ResultAck:
            with self._stage_lock:  # no claim may see the run as done between these two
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

    def _record_failure(self, row: Any, res: pbm.Result) -> pbm.ResultAck:
        fatal = res.status == pbm.Result.FATAL
        delay = res.retry_delay_s if res.status == pbm.Result.RETRY and res.retry_delay_s > 0 else None
        error = res.error or "handler failed without a message"
        state = self.table.fail_attempt(row.job_id, error, fatal=fatal, delay_s=delay)
        if state == FAILED:
            failure = pbm.JobFailure(job_id=row.job_id, kind=row.kind, index=row.index, attempts=row.attempts, error=error)
            with self._store_lock:
                self.writer.write("/failures", failure, int(time.time_ns()))
                self.writer.commit()
            log.error("job %s failed after %d attempts: %s", row.job_id, row.attempts, error.splitlines()[-1] if error else "")
        return pbm.ResultAck(accepted=True, reason=state)

    def _record_failed(self, job_ids: list[str]) -> None:
        """A /failures record for each of these jobs that has now failed for good (a lapsed lease or
        a lost worker on its last attempt), as for a handler's error: `inspect` shows them all."""
        for jid in job_ids:
            row = self.table.get(jid)
            if row is not None and row.state == FAILED:
                failure = pbm.JobFailure(job_id=row.job_id, kind=row.kind, index=row.index, attempts=row.attempts,
                                         error=row.error or "")
                with self._store_lock:
                    self.writer.write("/failures", failure, int(time.time_ns()))
                    self.writer.commit()
                log.error("job %s failed after %d attempts: %s", row.job_id, row.attempts, row.error)

    def _on_lease(self, sample: zenoh.Sample) -> None:
        size = payload_len(sample)
        if size > MAX_LEASE_BYTES:
            self._reject("lease_oversized", f"{size} bytes on {sample.key_expr}")
            return
        data = payload_bytes(sample)
        try:
            lease = pbm.Lease.FromString(data)
        except Exception as exc:  # noqa: BLE001
            self._reject("lease_malformed", repr(exc))
            return
        if lease.job_id != keys.last_segment(str(sample.key_expr)):
            self._reject("lease_malformed", f"lease for {lease.job_id!r} on {sample.key_expr}")
            return
        self.table.renew(lease.job_id, lease.worker_id, self.lease_s)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        """Liveliness per (worker, kind): a DELETE requeues only that worker's jobs of that kind.
        zenoh sends the DELETE only when the last token under the key is gone, so a peer that
        declares and drops a live worker's own key cannot release its jobs, and one that drops
        a key of another kind touches none of them."""
        parts = str(sample.key_expr).split("/")
        kind, worker = parts[-2], parts[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            self._alive.discard((worker, kind))
            kinds = self.workers.get(worker, set())
            kinds.discard(kind)
            if not kinds:
                self.workers.pop(worker, None)
            requeued = self.table.requeue_worker(worker, kind)
            if requeued:
                log.warning("worker %s left (%s); requeued %s", worker, kind, ", ".join(requeued))
                self._record_failed(requeued)
        else:
            self._alive.add((worker, kind))
            self.workers.setdefault(worker, set()).add(kind)

    def _reap(self) -> None:
        while not self._stop.wait(0.25):
            expired = self.table.requeue_expired()
            if expired:
                log.warning("leases lapsed: %s", ", ".join(expired))
                self._record_failed(expired)
            try:
                self._events.put(json.dumps(self.status()))
            except Exception:  # noqa: BLE001 - session closing
                return

    # ---------------------------------------------------------------- status and store reads
    def status(self) -> dict[str, Any]:
        st = self.stats
        span = (st.last_image_s - st.first_image_s) if st.first_image_s and st.last_image_s else 0.0
        elapsed = time.time() - st.started_s
        return {
            "run": self.run,
            "counts": self.table.counts(),
            "workers": {w: sorted(k) for w, k in sorted(self.workers.items())},
            "images": st.images,
            "images_per_s": st.images / elapsed if elapsed > 0 else 0.0,
            "images_per_s_steady": (st.images / span) if span > 0 else 0.0,
            "rejected": dict(st.rejected),
            "refused": read_counts(self.refusals_file),
            "assets": {"files": len(self.assets.paths), "served": st.assets_served, "bytes": st.asset_bytes},
            "failures": [{"job_id": r.job_id, "attempts": r.attempts, "error": (r.error or "")[-2000:]} for r in self.table.failures()],
            "unserved_kinds": self.unserved_kinds(),
            "stopped": self.stopped,
            "done": self.is_done(),
        }

    def unserved_kinds(self) -> list[str]:
        """Kinds with queued jobs that no live worker serves: the run waits for a worker of that kind."""
        served = {k for _, k in self._alive}
        return sorted(k for k, c in self.table.counts().items() if c.get("queued", 0) and k not in served)

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(self.status()).encode())

    def _on_asset(self, query: zenoh.Query) -> None:
        sha = keys.last_segment(str(query.key_expr))
        try:
            data = self.assets.read(sha)
        except KeyError:
            self._reject("asset_unknown", sha[:80])
            query.reply_err(b"no such asset in this run")
            return
        except (OSError, ValueError) as exc:
            self._reject("asset_unreadable", f"{sha[:12]}: {exc}")
            log.error("asset %s cannot be served: %s", sha[:12], exc)
            query.reply_err(str(exc).encode())
            return
        self.stats.assets_served += 1
        self.stats.asset_bytes += len(data)
        query.reply(query.key_expr, data)

    def _on_store_read(self, query: zenoh.Query) -> None:
        self._read_store(query, self.folder, self.cfg.class_names)

    def _store_reader(self, folder: Path) -> Any:
        def serve(query: zenoh.Query) -> None:
            from factory.store.reader import read_metadata

            names = json.loads(read_metadata(folder).get("physim.run", {}).get("class_names", "[]"))
            self._read_store(query, folder, names)
        return serve

    def _read_store(self, query: zenoh.Query, folder: Path, class_names: list[str]) -> None:
        """index | scene/<scene> (every view, one RenderOutput) | sample/<scene>/<view> |
        checkpoint (the newest, as stored) of one run folder."""
        from factory.store.dataset import read_index, read_view, read_views
        from factory.store.reader import latest_checkpoint_bytes

        parts = str(query.key_expr).split("/store/read/", 1)[1].split("/")
        if parts == ["index"]:
            index = read_index(folder)
            index["class_names"] = class_names or index["class_names"]
            query.reply(query.key_expr, json.dumps(index).encode())
        elif parts == ["checkpoint"]:
            found = latest_checkpoint_bytes(folder)
            if found is None:
                query.reply_err(f"run {folder.name} holds no checkpoint".encode())
            else:
                query.reply(query.key_expr, found[1])
        elif len(parts) == 2 and parts[0] == "scene" and parts[1].isdigit():
            scene = int(parts[1])
            out = pbm.RenderOutput(scene_index=scene)
            out.views.extend(v for _, v in sorted(read_views(folder, scene).items()))
            if not out.views:
                query.reply_err(f"no views of scene {scene}".encode())
            else:
                query.reply(query.key_expr, out.SerializeToString())
        elif len(parts) == 3 and parts[0] == "sample" and parts[1].isdigit() and parts[2].isdigit():
            view = read_view(folder, int(parts[1]), int(parts[2]))
            if view is None:
                query.reply_err(f"no sample scene {parts[1]} view {parts[2]}".encode())
            else:
                query.reply(query.key_expr, view.SerializeToString())
        else:
            query.reply_err(b"store/read/index, store/read/scene/<scene>, store/read/sample/<scene>/<view> or store/read/checkpoint")

    # ---------------------------------------------------------------- lifecycle
    def is_done(self) -> bool:
        return self.table.unfinished() == 0

    def wait(self, timeout_s: float | None = None, poll_s: float = 0.1) -> bool:
        deadline = None if timeout_s is None else time.time() + timeout_s
        while not self.is_done():
            if self.stopped is not None or (deadline is not None and time.time() > deadline):
                return False
            time.sleep(poll_s)
        return True

    def close(self) -> None:
        self._stop.set()
        if self.session is not None:  # wake the threads blocked in recv()
            wake = [keys.claim(self.run, "_wake"), keys.result(self.run, "_wake")]
            wake += [keys.store_read(name, "_wake") for name, _, _ in self._store_queues]
            for key in wake:
                try:
                    for _ in self.session.get(key, timeout=1.0):
                        pass
                except Exception:  # noqa: BLE001
                    pass
        for t in self._threads:
            t.join(timeout=5)
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        if self.session is not None:
            self.session.close()
            self.session = None
        with self._store_lock:
            try:
                self.writer.finish()
            except OSError as exc:  # e.g. the disk is full: the shard stays open-ended, recovered on restart
                log.error("could not finish the current shard: %s", exc)
        self.table.close()

    def __enter__(self) -> Coordinator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
