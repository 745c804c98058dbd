"""admin/cancel: an administrator cancels the run. Every queued and leased job fails with the
reason given (a /failures record each, so `factory inspect` shows them), the run takes no new
jobs, a worker's later result for a cancelled job is refused, and the status says why the
run ended. What is stored stays. Only the `admin` role may query admin/* on a secure
coordinator (the ACL refuses and counts everyone else)."""

from __future__ import annotations

import json
from collections.abc import Callable

import zenoh

from factory.coordinator.common import Reject, log
from factory.queue import keys
from factory.queue.jobs import JobTable
from factory.queue.session import payload_bytes, payload_len

MAX_ADMIN_BYTES = 4096
MAX_REASON_CHARS = 500


class AdminService:
    def __init__(self, run: str, table: JobTable, *, record_failed: Callable[[list[str]], None], reject: Reject) -> None:
        self.run = run
        self.table = table
        self.record_failed = record_failed  # the liveness service's /failures writer
        self.reject = reject

    def cancel(self, reason: str, by: str = "") -> dict:
        """Cancel the run; {"run", "cancelled": n jobs, "reason", "already"}. Cancelling twice
        keeps the first reason; a finished run is left as it is."""
        before = self.table.cancelled()
        if before is not None:
            return {"run": self.run, "cancelled": 0, "reason": f"already {before}", "already": True}
        if self.table.unfinished() == 0:
            return {"run": self.run, "cancelled": 0, "reason": "the run had already finished", "already": True}
        why = f"cancelled by {by or 'an administrator'}: {reason}" if reason else f"cancelled by {by or 'an administrator'}"
        ids = self.table.cancel(why)
        log.warning("run %s %s (%d unfinished jobs failed)", self.run, why, len(ids))
        self.record_failed(ids)
        return {"run": self.run, "cancelled": len(ids), "reason": why, "already": False}

    def on_cancel(self, query: zenoh.Query) -> None:
        """A cancel needs the exact key (a wildcard query such as factory/v1/** that reaches
        this queryable cancels nothing) and a JSON payload naming this run."""
        if str(query.key_expr) != keys.admin(self.run, "cancel"):
            self.reject("admin_wildcard", str(query.key_expr)[:200])
            query.reply_err(b"a cancel must name its run's admin/cancel key exactly")
            return
        size = payload_len(query)
        if size > MAX_ADMIN_BYTES:
            self.reject("admin_oversized", f"{size} bytes")
            query.reply_err(b"admin request too large")
            return
        try:
            req = json.loads(payload_bytes(query) or b"{}")
            if not isinstance(req, dict):
                raise ValueError("expected a JSON object")
            reason, by = req.get("reason", ""), req.get("by", "")
            if not isinstance(reason, str) or not isinstance(by, str):
                raise ValueError("reason and by must be strings")
            if req.get("run") != self.run:
                raise ValueError(f"the request names run {req.get('run')!r}, not {self.run!r}")
        except ValueError as exc:  # (json.JSONDecodeError and UnicodeDecodeError are ValueErrors)
            self.reject("admin_malformed", repr(exc)[:200])
            query.reply_err(f"malformed cancel request: {exc}".encode())
            return
        out = self.cancel(reason[:MAX_REASON_CHARS], by[:100])
        query.reply(query.key_expr, json.dumps(out).encode())
