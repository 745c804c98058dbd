"""status: the run's progress as one JSON object (the status queryable, events/progress and
`factory status` all show it)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import zenoh

from factory.coordinator.common import CoordinatorStats, Fleet, RunState
from factory.queue import keys
from factory.queue.blobs import AssetService
from factory.queue.jobs import JobTable
from factory.queue.refusals import read_counts

MAX_LISTED = 50  # failed jobs listed in a status object (all are counted; `factory inspect` shows every one)


class StatusService:
    def __init__(self, run: str, table: JobTable, stats: CoordinatorStats, *, fleet: Fleet, assets: AssetService,
                 refusals_file: Path | None, state: RunState, needs_backend: str | None = None) -> None:
        self.run = run
        self.table = table
        self.stats = stats
        self.fleet = fleet
        self.assets = assets
        self.refusals_file = refusals_file  # transport refusals counted from zenoh's log (factory.queue.refusals)
        self.state = state
        self.needs_backend = needs_backend  # the render backend beyond pybullet's the run is drawn with (cycles)

    def status(self) -> dict[str, Any]:
        st = self.stats
        span = (st.last_image_s - st.first_image_s) if st.first_image_s and st.last_image_s else 0.0
        elapsed = time.time() - st.started_s
        out: dict[str, Any] = {
            "run": self.run,
            "counts": self.table.counts(),
            "workers": {w: sorted(k) for w, k in sorted(self.fleet.workers().items())},
            "images": st.images,
            "images_per_s": st.images / elapsed if elapsed > 0 else 0.0,
            "images_per_s_steady": (st.images / span) if span > 0 else 0.0,
            "rejected": dict(st.rejected),
            "reaper_errors": st.reaper_errors,
            "released": st.released,
            "refused": read_counts(self.refusals_file),
            "assets": {"files": len(self.assets.paths), "served": st.assets_served, "bytes": st.asset_bytes},
            # the first MAX_LISTED failed jobs (a cancelled 100k-job run keeps status small), and how many
            "failures": [{"job_id": r.job_id, "attempts": r.attempts, "error": (r.error or "")[-2000:]}
                         for r in self.table.failures(MAX_LISTED)],
            "failed": self.table.failed(),
            "unserved_kinds": self.unserved_kinds(),
            "stopped": self.state.stopped,
            "cancelled": self.table.cancelled(),
            "done": self.table.unfinished() == 0,
        }
        if self.needs_backend is not None:  # only a run drawn with a backend a worker may lack says it
            out["unserved_backends"] = self.unserved_backends()
        return out

    def unserved_kinds(self) -> list[str]:
        """Kinds with queued jobs that no live worker serves: the run waits for a worker of that kind."""
        served = self.fleet.served_kinds()
        return sorted(k for k, c in self.table.counts().items() if c.get("queued", 0) and k not in served)

    def unserved_backends(self) -> list[str]:
        """The run's render backend when render jobs are queued, live workers serve render and none
        of them said it can run that backend: the run waits for a worker that can."""
        need = self.needs_backend
        if need is None or not self.table.counts().get("render", {}).get("queued", 0) or "render" not in self.fleet.served_kinds():
            return []
        return [] if self.fleet.renders_with(need) else [need]

    def on_status(self, query: zenoh.Query) -> None:
        query.reply(keys.status(self.run), json.dumps(self.status()).encode())  # this run's own key (a query may be for run *)
