"""The coordinator: job table + zenoh endpoints + MCAP store, wired together. Each endpoint's
work is a service of its own (claims, results, liveness, status, store reads, assets); this
class builds them over one job table and one shard writer, recovers the run folder, opens the
session, declares the keys, starts the threads and closes it all."""

from __future__ import annotations

import itertools
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from factory.coordinator.address import forget_address, note_address
from factory.coordinator.admin import AdminService
from factory.coordinator.asset_service import AssetHandler
from factory.coordinator.claims import ClaimService
from factory.coordinator.common import MAX_PAYLOAD_BYTES, CoordinatorStats, Fleet, Rejections, RunState, log, needed_backend
from factory.coordinator.liveness import LivenessService
from factory.coordinator.recovery import check_same_config, recover_store, run_metadata
from factory.coordinator.results import ResultService
from factory.coordinator.status import StatusService
from factory.coordinator.store_service import StoreReadService, serve_queries
from factory.errors import ConfigError, FactoryError
from factory.pipelines.base import Pipeline
from factory.queue import keys
from factory.queue.blobs import AssetService, asset_key
from factory.queue.jobs import JobTable
from factory.queue.session import make_config
from factory.scene.spec import SceneConfig
from factory.store.writer import ShardWriter

ENQUEUE_CHUNK = 10_000  # initial jobs made and queued at a time (their payloads carry the configuration)


class Coordinator:
    """One run's coordinator (see the package docstring for its services)."""

    def __init__(self, cfg: SceneConfig, out: Path, *, listen: list[str], mode: str = "router", lease_s: float = 10.0,
                 max_attempts: int = 3, backoff_base_s: float = 0.5, shard_bytes: int = 256 * 1024 * 1024,
                 max_payload_bytes: int = MAX_PAYLOAD_BYTES, pipeline: Pipeline, zenoh_config: str | None = None,
                 serve_runs: dict[str, Path] | None = None,
                 connect: list[str] | None = None, refusals_file: Path | None = None) -> None:
        self.cfg = cfg
        self.refusals_file = refusals_file  # transport refusals counted from zenoh's log (factory.queue.refusals)
        self.run = cfg.name
        self.folder = Path(out) / self.run
        self._made_folder = not self.folder.exists()  # removed again if the session cannot open (nothing was served)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.listen, self.mode = listen, mode
        self.connect = list(connect or [])  # join an existing zenoh router (its workers reach us through it)
        self.stats = CoordinatorStats()
        self.pipeline = pipeline
        self.serve_runs = {n: Path(f) for n, f in (serve_runs or {}).items()}  # other runs read through our store API
        for name, folder in self.serve_runs.items():
            if name == self.run or not folder.is_dir():
                raise ConfigError(str(folder), "serve_runs", f"run {name!r} must be another run's existing folder")
        self.zenoh_config = zenoh_config
        pipe_cfg = getattr(self.pipeline, "cfg", None)
        self.assets = AssetService(cfg, *([pipe_cfg] if pipe_cfg is not None and pipe_cfg is not cfg else []),
                                   files=self.pipeline.asset_files)
        self.table = JobTable(self.folder / "jobs.sqlite", max_attempts=max_attempts, backoff_base_s=backoff_base_s)
        check_same_config(self.table, self.pipeline, self.folder)
        self.fleet = Fleet()  # the live workers and their kinds
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._store_queues: list[tuple[str, Any, Any]] = []  # (run, queryable, serve) of store reads
        self._wake_keys: list[str] = []  # a key each queryable thread listens on: close() asks it once to wake it
        self.unjoined: list[str] = []  # threads still running after close() waited for them (none, normally)
        self._store_lock = threading.Lock()
        self._state = RunState(self.table)  # `stopped` and the stage lock
        recover_store(self.folder, self.table, self.pipeline, self.stats)
        self.writer = ShardWriter(self.folder, metadata=run_metadata(cfg, self.pipeline, self.run), max_bytes=shard_bytes)
        jobs = iter(self.pipeline.initial_jobs())  # queued in chunks, before any claim is served
        while chunk := list(itertools.islice(jobs, ENQUEUE_CHUNK)):
            self.table.add(chunk)
        self.table.add(self.pipeline.stage_jobs(self.table))  # a restart after the last render
        self.session: zenoh.Session | None = None
        self._decls: list[Any] = []

        # The services, each given only what it uses.
        rejections = Rejections(self.stats)
        self._guard = rejections.guard
        self.claims = ClaimService(self.table, self.pipeline, self.run, lease_s=lease_s, fleet=self.fleet,
                                   state=self._state, reject=rejections.reject)
        self.liveness = LivenessService(self.table, lease_s=lease_s, fleet=self.fleet, stats=self.stats, state=self._state,
                                        writer=self.writer, store_lock=self._store_lock, reject=rejections.reject)
        self.results = ResultService(self.table, self.pipeline, writer=self.writer, store_lock=self._store_lock,
                                     stats=self.stats, state=self._state, reject=rejections.reject,
                                     next_jobs=self.claims.claim_for, max_payload_bytes=max_payload_bytes)
        self.status_service = StatusService(self.run, self.table, self.stats, fleet=self.fleet, assets=self.assets,
                                            refusals_file=refusals_file, state=self._state,
                                            needs_backend=needed_backend(self.pipeline, "render"))
        self.store_reads = StoreReadService(self.run, self.folder, cfg.class_names, self.serve_runs)
        self.asset_handler = AssetHandler(self.assets, self.stats, rejections.reject)
        self.admin = AdminService(self.run, self.table, record_failed=self.liveness.record_failed, reject=rejections.reject)

    # ---------------------------------------------------------------- settings the services share
    @property
    def lease_s(self) -> float:
        return self.claims.lease_s

    @lease_s.setter
    def lease_s(self, value: float) -> None:  # claims grant leases of this length, renewals extend by it
        self.claims.lease_s = self.liveness.lease_s = value

    @property
    def workers(self) -> dict[str, set[str]]:
        """Each live worker's kinds (a copy)."""
        return self.fleet.workers()

    @property
    def max_payload_bytes(self) -> int:
        return self.results.max_payload_bytes

    @max_payload_bytes.setter
    def max_payload_bytes(self, value: int) -> None:
        self.results.max_payload_bytes = value

    @property
    def stopped(self) -> str | None:
        """Why this coordinator stopped serving (the store failed), or None."""
        return self._state.stopped

    @stopped.setter
    def stopped(self, why: str | None) -> None:
        self._state.stopped = why

    # ---------------------------------------------------------------- zenoh
    def start(self) -> Coordinator:
        try:
            self.session = zenoh.open(make_config(mode=self.mode, listen=self.listen, connect=self.connect,
                                                  config_file=self.zenoh_config))
        except zenoh.ZError as exc:  # e.g. the port is taken: nothing is served, nothing is left behind
            self.close()
            if self._made_folder:
                shutil.rmtree(self.folder, ignore_errors=True)
            raise session_error(exc, self.listen, self.connect) from exc
        s, run = self.session, self.run
        # Served by our own threads from zenoh's FIFO channels (blocking recv is the fastest path).
        self._claims_q = s.declare_queryable(keys.claim(run, "*"))
        self._results_q = s.declare_queryable(keys.result(run, "*"))
        self._wake_keys += [keys.claim(run, "_wake"), keys.result(run, "_wake")]
        self._decls += [self._claims_q, self._results_q]
        self._decls.append(s.declare_subscriber(keys.lease(run, "*"), self._guard("lease", self.liveness.on_lease)))
        self._decls.append(s.liveliness().declare_subscriber(keys.alive(run, "*", "*"), self._guard("alive", self.liveness.on_alive),
                                                             history=True))
        self._decls.append(s.declare_queryable(keys.status(run), self._guard("status", self.status_service.on_status)))
        # Store reads (a whole scene's images per request) run on threads of their own, one per
        # served run, so a slow read never holds a zenoh thread that claims and leases need.
        for name, serve in self.store_reads.readers():
            q = s.declare_queryable(keys.store_read(name, "**"))
            self._decls.append(q)
            self._wake_keys.append(keys.store_read(name, "_wake"))
            self._store_queues.append((name, q, self._guard("store", serve)))
        # assets (meshes, textures, collision files) by sha256, on a thread of their own
        self._assets_q = s.declare_queryable(asset_key(run, "*"))
        self._decls.append(self._assets_q)
        self._wake_keys.append(asset_key(run, "_wake"))
        self._store_queues.append((f"{run}-assets", self._assets_q, self._guard("asset", self.asset_handler.on_asset)))
        self._decls.append(s.declare_queryable(keys.admin(run, "cancel"), self._guard("admin", self.admin.on_cancel)))
        self._events = s.declare_publisher(keys.events(run, "progress"))
        targets: list[tuple[str, Any, tuple[Any, ...]]] = [
            ("claims", self.claims.serve, (self._claims_q, self._stop)),
            ("results", self.results.serve, (self._results_q, self._stop)),
            ("reaper", self.liveness.reap, (self._stop, self._events, self.status)),
        ]
        targets += [(f"store-{name}", serve_queries, (q, serve, self._stop)) for name, q, serve in self._store_queues]
        for name, target, args in targets:
            t = threading.Thread(target=target, args=args, name=f"coordinator-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        endpoints = self.listen or self.connect
        if endpoints:  # where `factory status` finds us without --connect
            note_address(self.folder, endpoints, secure=any(e.split("/", 1)[0] in ("tls", "quic") for e in endpoints))
        return self

    # ---------------------------------------------------------------- status
    def status(self) -> dict[str, Any]:
        return self.status_service.status()

    def unserved_kinds(self) -> list[str]:
        """Kinds with queued jobs that no live worker serves: the run waits for a worker of that kind."""
        return self.status_service.unserved_kinds()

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

    def linger(self, grace_s: float = 10.0, poll_s: float = 0.1) -> bool:
        """After the run is done: keep answering until every live worker has left (a worker of
        `--exit-when-done` leaves once its claims are answered "done"), at most `grace_s`, so
        no worker is left asking a coordinator that is gone. True when all have left."""
        deadline = time.time() + grace_s
        while self.fleet and time.time() < deadline:
            time.sleep(poll_s)
        return not self.fleet

    def close(self) -> None:
        self._stop.set()
        forget_address(self.folder)
        if self.session is not None:  # wake the threads blocked in recv(): one query on each one's own key
            for key in self._wake_keys:
                try:
                    for _ in self.session.get(key, timeout=1.0):
                        pass
                except Exception:  # noqa: BLE001
                    pass
        for t in self._threads:
            t.join(timeout=5)
        self.unjoined = [t.name for t in self._threads if t.is_alive()]
        if self.unjoined:
            log.warning("threads still running at close: %s", ", ".join(self.unjoined))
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


def session_error(exc: Exception, listen: list[str], connect: list[str]) -> FactoryError:
    """Zenoh's refusal to open the coordinator's session, in one line: a taken port named as such."""
    text = str(exc)
    if "address already in use" in text.lower() or "addrinuse" in text.lower():
        taken = next((e for e in listen if e.rsplit(":", 1)[-1] in text), None) or ", ".join(listen)
        return FactoryError(f"address {taken} is in use (another coordinator?); choose a free port or stop the other process")
    where = ", ".join(listen) if listen else f"the router at {', '.join(connect)}"
    return FactoryError(f"cannot open the coordinator's zenoh session on {where}: {text.splitlines()[0][:300] if text else type(exc).__name__}")
