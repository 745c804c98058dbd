"""What every coordinator service shares: the wire limits, the counters, how a refusal is
counted and logged, and the run's stop switch (the store failed: serve nothing more)."""

from __future__ import annotations

import hmac
import logging
import sqlite3
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from factory.queue.jobs import JobTable

# Every service logs under the one name the coordinator always had (log lines show it).
log = logging.getLogger("factory.coordinator")

MAX_PAYLOAD_BYTES = 256 * 1024 * 1024
MAX_CLAIM_BYTES = 4096
MAX_LEASE_BYTES = 1024
MAX_JOBS_PER_CLAIM = 64  # jobs one claim (or one ResultBatch) may carry
MIN_CLAIMANT_BYTES, MAX_CLAIMANT_BYTES = 16, 64  # a claim's session secret (ClaimRequest.claimant)

Reject = Callable[[str, str], None]  # reject(reason, detail): counted in stats.rejected, logged
NEEDS_BACKEND = "needs-backend"  # a ClaimReply.reason: "needs-backend <name>: ..."
EXTRA_RENDER_BACKENDS = ("cycles",)  # render backends a worker must say it has (pybullet's it always has)
MAX_BACKENDS = 8  # render backends read from one claim


def needed_backend(pipeline: Any, kind: str) -> str | None:
    """The render backend beyond pybullet's that a run's jobs of `kind` are drawn with, or None."""
    cfg = getattr(pipeline, "cfg", None)
    backend = getattr(getattr(cfg, "render", None), "backend", None)
    needed = kind == "render" and kind in getattr(pipeline, "kinds", ()) and backend in EXTRA_RENDER_BACKENDS
    return backend if needed else None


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
    reaper_errors: int = 0  # lease-reaper steps that raised (logged; the reaper goes on)
    released: int = 0  # jobs given back unstarted by stopping workers (queued again, no attempt spent)


MAX_LOGGED_PER_S = 20  # refusals logged one by one each second; the rest are counted and summed up


class Rejections:
    """A refused message is counted by reason and logged (at most MAX_LOGGED_PER_S a second,
    then one line with how many more: a flood of forged messages must not flood the log, nor
    block the serving threads on a slow log reader); an error in a zenoh callback too."""

    def __init__(self, stats: CoordinatorStats) -> None:
        self.stats = stats
        self._lock = threading.Lock()
        self._second = 0
        self._logged = 0
        self._unlogged: Counter[str] = Counter()

    def reject(self, reason: str, detail: str) -> None:
        now = int(time.monotonic())
        with self._lock:  # zenoh's callbacks run on several threads: a count is a read and a write
            self.stats.rejected[reason] += 1
            if now != self._second:
                skipped, self._unlogged = self._unlogged, Counter()
                self._second, self._logged = now, 0
            else:
                skipped = Counter()
            quiet = self._logged >= MAX_LOGGED_PER_S
            if quiet:
                self._unlogged[reason] += 1
            else:
                self._logged += 1
        if skipped:
            log.warning("rejected, not logged one by one: %s", ", ".join(f"{n} {r}" for r, n in sorted(skipped.items())))
        if not quiet:
            log.warning("rejected (%s): %s", reason, detail)

    def guard(self, what: str, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """zenoh swallows exceptions raised in callbacks: log and count them instead."""
        def wrapped(arg: Any) -> None:
            try:
                fn(arg)
            except Exception as exc:  # noqa: BLE001
                with self._lock:
                    self.stats.rejected[f"{what}_error"] += 1
                log.exception("error in %s callback: %s", what, exc)
        return wrapped


class Fleet:
    """The live workers: the (worker, kind) pairs whose liveliness token is up, and the kinds
    each worker serves. Changed from zenoh's callback threads and read by the claim, status and
    reaper threads: every access is under one lock, and readers get copies."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._alive: set[tuple[str, str]] = set()
        self._kinds: dict[str, set[str]] = {}
        self._claimant: dict[str, bytes] = {}  # worker id -> the claimant hash of the session that claims as it
        self._backends: dict[str, frozenset[str]] = {}  # live worker id -> the render backends its last claim listed

    def up(self, worker: str, kind: str) -> None:
        with self._lock:
            self._alive.add((worker, kind))
            self._kinds.setdefault(worker, set()).add(kind)

    def down(self, worker: str, kind: str) -> None:
        with self._lock:
            self._alive.discard((worker, kind))
            kinds = self._kinds.get(worker, set())
            kinds.discard(kind)
            if not kinds:
                self._kinds.pop(worker, None)
            if not any(w == worker for w, _ in self._alive):  # gone: its id is free for a new session
                self._claimant.pop(worker, None)
                self._backends.pop(worker, None)

    def bind(self, worker: str, claimant: bytes) -> bool:
        """The first session to claim as `worker` (while its liveliness is up) owns the id: a claim
        from another session naming it is refused until every token of that worker is gone."""
        with self._lock:
            held = self._claimant.setdefault(worker, claimant)
            return hmac.compare_digest(held, claimant)

    def serves(self, worker: str, kind: str) -> None:
        """A worker was handed jobs of `kind` (it is listed with that kind in status)."""
        with self._lock:
            self._kinds.setdefault(worker, set()).add(kind)

    def advertise(self, worker: str, backends: frozenset[str]) -> None:
        """The render backends a live worker's claim listed (a worker not alive is not recorded)."""
        with self._lock:
            if any(w == worker for w, _ in self._alive):
                self._backends[worker] = backends

    def renders_with(self, backend: str) -> bool:
        """Whether a live render worker said it can run `backend`."""
        with self._lock:
            return any(backend in b for w, b in self._backends.items() if (w, "render") in self._alive)

    def is_alive(self, worker: str, kind: str) -> bool:
        with self._lock:
            return (worker, kind) in self._alive

    def alive(self) -> set[tuple[str, str]]:
        with self._lock:
            return set(self._alive)

    def workers(self) -> dict[str, set[str]]:
        with self._lock:
            return {w: set(k) for w, k in self._kinds.items()}

    def served_kinds(self) -> set[str]:
        with self._lock:
            return {k for _, k in self._alive}

    def __bool__(self) -> bool:
        with self._lock:
            return bool(self._alive)


class RunState:
    """Whether the coordinator still serves (`stopped` says why not), and the stage lock:
    a job marked done and the next stage's jobs it unlocks are one step for every claim."""

    def __init__(self, table: JobTable) -> None:
        self.table = table
        self.stopped: str | None = None  # why this coordinator stopped serving (the store failed)
        self.stage_lock = threading.Lock()

    def halt(self, why: str) -> None:
        """The store cannot take results (disk full, I/O error): stop handing out jobs and
        accepting results, say why in status; a restart recovers what is durable."""
        if self.stopped is None:
            self.stopped = why
            log.error("coordinator stopped: %s", why)

    def halt_on_storage(self, exc: BaseException) -> None:
        if isinstance(exc, (OSError, sqlite3.OperationalError)):
            self.halt(f"the store failed: {exc}")

    def run_done(self) -> bool:
        with self.stage_lock:
            return self.table.unfinished() == 0
