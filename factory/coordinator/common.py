"""What every coordinator service shares: the wire limits, the counters, how a refusal is
counted and logged, and the run's stop switch (the store failed: serve nothing more)."""

from __future__ import annotations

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

Reject = Callable[[str, str], None]  # reject(reason, detail): counted in stats.rejected, logged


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


class Rejections:
    """A refused message is counted by reason and logged; an error in a zenoh callback too."""

    def __init__(self, stats: CoordinatorStats) -> None:
        self.stats = stats

    def reject(self, reason: str, detail: str) -> None:
        self.stats.rejected[reason] += 1
        log.warning("rejected (%s): %s", reason, detail)

    def guard(self, what: str, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """zenoh swallows exceptions raised in callbacks: log and count them instead."""
        def wrapped(arg: Any) -> None:
            try:
                fn(arg)
            except Exception as exc:  # noqa: BLE001
                self.stats.rejected[f"{what}_error"] += 1
                log.exception("error in %s callback: %s", what, exc)
        return wrapped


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
