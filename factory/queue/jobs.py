"""The durable job table: SQLite in WAL mode (survives kill -9 of the coordinator)."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

from factory.queue.backoff import compute_backoff

QUEUED, LEASED, DONE, FAILED = "queued", "leased", "done", "failed"
STATES = (QUEUED, LEASED, DONE, FAILED)

SIMULATE, RENDER, TRAIN, REGISTER = "simulate", "render", "train", "register"  # the pipelines' job kinds


def job_id(kind: str, index: int) -> str:
    """A job's id: its kind and index (a scene, a round, a capture)."""
    return f"{kind}-{index:06d}"


SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
  job_id TEXT PRIMARY KEY, kind TEXT NOT NULL, idx INTEGER NOT NULL, seed INTEGER NOT NULL,
  payload BLOB NOT NULL, state TEXT NOT NULL, attempts INTEGER NOT NULL DEFAULT 0,
  worker TEXT, lease_deadline REAL, not_before REAL NOT NULL DEFAULT 0, error TEXT, done_at REAL
);
-- claims walk the queued jobs of a kind in idx order and stop at the first one due, so a
-- claim costs the same with 10 or 100,000 jobs queued (an index on not_before first made
-- SQLite sort every queued job per claim); lapsed leases and a lost worker's jobs are found
-- by index too
DROP INDEX IF EXISTS jobs_claim;
CREATE INDEX IF NOT EXISTS jobs_claim_order ON jobs(kind, state, idx);
CREATE INDEX IF NOT EXISTS jobs_lease ON jobs(state, lease_deadline);
CREATE INDEX IF NOT EXISTS jobs_worker ON jobs(state, worker);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
-- every attempt handed out: to whom, the sha256 of its grant token (the token itself is only in
-- the claim reply) and of the claimant secret of the session that claimed it
CREATE TABLE IF NOT EXISTS grants (job_id TEXT NOT NULL, attempt INTEGER NOT NULL, worker TEXT NOT NULL,
  PRIMARY KEY (job_id, attempt));
"""
GRANT_COLUMNS = (("token_hash", "BLOB"), ("claimant_hash", "BLOB"))
TOKEN_BYTES = 16  # 128 random bits a grant


def digest(secret: bytes) -> bytes:
    return hashlib.sha256(secret).digest()


def same_secret(presented: bytes, stored_hash: bytes | None) -> bool:
    """Whether `presented` is the secret whose sha256 is `stored_hash`, in constant time."""
    return stored_hash is not None and hmac.compare_digest(digest(presented), bytes(stored_hash))


@dataclass(frozen=True)
class JobRow:
    job_id: str
    kind: str
    index: int
    seed: int
    payload: bytes
    state: str
    attempts: int
    worker: str | None
    error: str | None
    token: bytes = b""  # the grant token, on the rows a claim or a redelivery hands out (else empty)


@dataclass(frozen=True)
class NewJob:
    job_id: str
    kind: str
    index: int
    seed: int
    payload: bytes


class JobTable:
    def __init__(self, path: Path, *, max_attempts: int = 3, backoff_base_s: float = 0.5) -> None:
        self.path = path
        self.max_attempts = max_attempts
        self.backoff_base_s = backoff_base_s
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")  # durable against process crashes
        self._db.executescript(SCHEMA)
        have = {r[1] for r in self._db.execute("PRAGMA table_info(grants)")}
        for name, kind in GRANT_COLUMNS:  # a table made before grants carried tokens
            if name not in have:
                self._db.execute(f"ALTER TABLE grants ADD COLUMN {name} {kind}")
        # jobs per kind and state, kept with every change under the lock: status, the reaper's
        # progress events and `wait` read them in O(1) (a GROUP BY over a large table, under its lock,
        # twice per status and every 0.25 s, would delay claims)
        self._n: dict[str, dict[str, int]] = {}
        self._recount()

    def _recount(self) -> None:
        """The counts from the table itself (at open, and after a rolled-back transaction)."""
        self._n = {}
        for kind, state, n in self._db.execute("SELECT kind, state, COUNT(*) FROM jobs GROUP BY kind, state"):
            self._n.setdefault(kind, dict.fromkeys(STATES, 0))[state] = n

    def _move(self, kind: str, old: str | None, new: str, k: int = 1) -> None:
        c = self._n.setdefault(kind, dict.fromkeys(STATES, 0))
        if old is not None:
            c[old] -= k
        c[new] += k

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # -- meta --
    def get_meta(self, key: str) -> str | None:
        with self._lock:
            row = self._db.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        return row[0] if row else None

    def set_meta(self, key: str, value: str) -> None:
        with self._lock:
            self._db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (key, value))

    # -- lifecycle --
    def add(self, jobs: list[NewJob]) -> None:
        """Queue new jobs (a job id already in the table is kept as it is). A cancelled run
        takes no new jobs: a later stage, or a restart's initial jobs, are not added."""
        with self._lock:
            if self._cancelled() is None:
                self._add(jobs)

    def _cancelled(self) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key='cancelled'").fetchone()
        return row[0] if row else None

    def cancelled(self) -> str | None:
        """Why the run was cancelled (`cancel`), or None."""
        with self._lock:
            return self._cancelled()

    def cancel(self, reason: str) -> list[str]:
        """Fail every queued and leased job with `reason`, in one transaction, and take no new
        jobs from now on (the run is over; its stored results stay). The ids cancelled."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                ids = [r[0] for r in self._db.execute("SELECT job_id FROM jobs WHERE state IN (?, ?) ORDER BY kind, idx",
                                                      (QUEUED, LEASED))]
                self._db.execute("UPDATE jobs SET state=?, error=?, lease_deadline=NULL WHERE state IN (?, ?)",
                                 (FAILED, reason, QUEUED, LEASED))
                self._db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES ('cancelled', ?)", (reason,))
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                self._recount()
                raise
            for c in self._n.values():
                c[FAILED] += c[QUEUED] + c[LEASED]
                c[QUEUED] = c[LEASED] = 0
            return ids

    def _add(self, jobs: list[NewJob]) -> None:
        by_kind: dict[str, list[NewJob]] = {}
        for j in jobs:
            by_kind.setdefault(j.kind, []).append(j)
        try:
            for kind, some in by_kind.items():  # per kind, to count what was new (ids already here are kept)
                cur = self._db.executemany(
                    "INSERT OR IGNORE INTO jobs(job_id, kind, idx, seed, payload, state) VALUES (?,?,?,?,?,?)",
                    [(j.job_id, j.kind, j.index, j.seed, j.payload, QUEUED) for j in some],
                )
                self._move(kind, None, QUEUED, cur.rowcount)
        except BaseException:
            self._recount()  # (outside a transaction, a failed insert may have stored some rows)
            raise

    def claim_many(self, kind: str, worker: str, lease_s: float, n: int, now: float | None = None,
                   claimant: bytes = b"") -> list[JobRow]:
        """Up to n jobs for one worker in one transaction (the same jobs, in the same order, as
        n claims one after another), each with a fresh grant token. `claimant`: the sha256 of
        the claiming session's secret (`digest`), kept with each grant."""
        if n <= 1:
            row = self.claim(kind, worker, lease_s, now, claimant)
            return [] if row is None else [row]
        out = []
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for _ in range(n):
                    row = self._claim_locked(kind, worker, lease_s, time.time() if now is None else now, claimant)
                    if row is None:
                        break
                    out.append(row)
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:  # SQLite may have rolled back itself (a full disk)
                    self._db.execute("ROLLBACK")
                self._recount()
                raise
        return out

    def redeliver(self, kind: str, worker: str, lease_s: float, n: int, now: float | None = None,
                  claimant: bytes = b"") -> list[JobRow]:
        """Up to n jobs of this kind leased to this worker by a claim of the same session (the
        same claimant hash), their leases renewed, the attempt unchanged, each with a new grant
        token (the old one was never received). A worker claims only when it holds no job of the
        kind, so such jobs were granted in a reply it never received (a claim answered after it
        gave up waiting, an ack lost in transit): handing them again keeps them from lapsing
        unworked. Another session naming the same worker id gets none of them."""
        now = time.time() if now is None else now
        with self._lock:
            found = self._db.execute(
                "SELECT j.job_id, g.claimant_hash FROM jobs j JOIN grants g ON g.job_id=j.job_id AND g.attempt=j.attempts "
                "WHERE j.kind=? AND j.state=? AND j.worker=? ORDER BY j.idx", (kind, LEASED, worker)).fetchall()
            ids = [j for j, h in found if h is not None and hmac.compare_digest(bytes(h), claimant)][:max(1, n)]
            out = []
            for j in ids:
                self._db.execute("UPDATE jobs SET lease_deadline=? WHERE job_id=?", (now + lease_s, j))
                row = self._get(j)
                if row is not None:
                    out.append(self._grant(row, worker, claimant))
            return out

    def claim(self, kind: str, worker: str, lease_s: float, now: float | None = None, claimant: bytes = b"") -> JobRow | None:
        with self._lock:
            return self._claim_locked(kind, worker, lease_s, time.time() if now is None else now, claimant)

    def _grant(self, row: JobRow, worker: str, claimant: bytes) -> JobRow:
        """Record the grant of the row's current attempt with a new random token; the row with it."""
        token = secrets.token_bytes(TOKEN_BYTES)
        self._db.execute("INSERT OR REPLACE INTO grants(job_id, attempt, worker, token_hash, claimant_hash) VALUES (?, ?, ?, ?, ?)",
                         (row.job_id, row.attempts, worker, digest(token), claimant))
        return replace(row, token=token)

    def _claim_locked(self, kind: str, worker: str, lease_s: float, now: float, claimant: bytes = b"") -> JobRow | None:
        row = self._db.execute(
            "SELECT job_id FROM jobs WHERE kind=? AND state=? AND not_before<=? ORDER BY idx LIMIT 1",
            (kind, QUEUED, now),
        ).fetchone()
        if row is None:
            return None
        self._db.execute(
            "UPDATE jobs SET state=?, worker=?, attempts=attempts+1, lease_deadline=? WHERE job_id=?",
            (LEASED, worker, now + lease_s, row[0]),
        )
        got = self._get(row[0])
        assert got is not None
        self._move(kind, QUEUED, LEASED)
        return self._grant(got, worker, claimant)

    def granted(self, job_id: str, worker: str, attempt: int, token: bytes) -> bool:
        """Whether attempt `attempt` of the job was handed to `worker` with this grant token (now,
        or before its lease lapsed)."""
        with self._lock:
            row = self._db.execute("SELECT token_hash FROM grants WHERE job_id=? AND attempt=? AND worker=?",
                                   (job_id, attempt, worker)).fetchone()
        return same_secret(token, row[0] if row else None)

    def claimant(self, job_id: str, attempt: int) -> bytes:
        """The claimant hash of the session that was granted this attempt (b"" if none)."""
        with self._lock:
            row = self._db.execute("SELECT claimant_hash FROM grants WHERE job_id=? AND attempt=?", (job_id, attempt)).fetchone()
        return bytes(row[0]) if row and row[0] is not None else b""

    def renew(self, job_id: str, worker: str, lease_s: float, now: float | None = None, *, attempt: int = 0,
              token: bytes = b"") -> str:
        """Extend the lease of the current grant. "ok", or why not: "bad_token" (no grant of
        this attempt to this worker has the token), "stale" (the grant is not the current one:
        done, requeued, handed again)."""
        now = time.time() if now is None else now
        with self._lock:
            g = self._db.execute("SELECT token_hash FROM grants WHERE job_id=? AND attempt=? AND worker=?",
                                 (job_id, attempt, worker)).fetchone()
            if not same_secret(token, g[0] if g else None):
                return "bad_token"
            cur = self._db.execute("UPDATE jobs SET lease_deadline=? WHERE job_id=? AND state=? AND worker=? AND attempts=?",
                                   (now + lease_s, job_id, LEASED, worker, attempt))
            return "ok" if cur.rowcount == 1 else "stale"

    def get(self, job_id: str) -> JobRow | None:
        with self._lock:
            return self._get(job_id)

    def _get(self, job_id: str) -> JobRow | None:
        r = self._db.execute(
            "SELECT job_id, kind, idx, seed, payload, state, attempts, worker, error FROM jobs WHERE job_id=?", (job_id,)
        ).fetchone()
        return JobRow(*r) if r else None

    def complete(self, job_id: str, followups: list[NewJob] = ()) -> str:  # type: ignore[assignment]
        """Mark done and enqueue follow-ups atomically. Returns ok | duplicate | unknown."""
        with self._lock:
            row = self._get(job_id)
            if row is None:
                return "unknown"
            if row.state == DONE:
                return "duplicate"
            self._db.execute("BEGIN")
            try:
                self._db.execute("UPDATE jobs SET state=?, done_at=?, lease_deadline=NULL WHERE job_id=?", (DONE, time.time(), job_id))
                self._move(row.kind, row.state, DONE)
                if self._cancelled() is None:  # (a result stored as the run was cancelled: done, nothing follows)
                    self._add(list(followups))
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:  # SQLite may have rolled back itself (a full disk)
                    self._db.execute("ROLLBACK")
                self._recount()
                raise
            return "ok"

    def fail_attempt(self, job_id: str, error: str, *, fatal: bool = False, delay_s: float | None = None,
                     now: float | None = None) -> str:
        """Requeue with backoff, or fail for good. Returns queued | failed | done | unknown."""
        now = time.time() if now is None else now
        with self._lock:
            row = self._get(job_id)
            if row is None:
                return "unknown"
            if row.state in (DONE, FAILED):
                return row.state
            if fatal or row.attempts >= self.max_attempts:
                self._db.execute("UPDATE jobs SET state=?, error=?, lease_deadline=NULL WHERE job_id=?", (FAILED, error, job_id))
                self._move(row.kind, row.state, FAILED)
                return FAILED
            delay = compute_backoff(row.attempts, base_s=self.backoff_base_s) if delay_s is None else delay_s
            self._db.execute(
                "UPDATE jobs SET state=?, error=?, worker=NULL, lease_deadline=NULL, not_before=? WHERE job_id=?",
                (QUEUED, error, now + delay, job_id),
            )
            self._move(row.kind, row.state, QUEUED)
            return QUEUED

    def release(self, job_id: str, attempt: int) -> bool:
        """A leased job its worker never started (it is stopping): queued again at once, the
        attempt not counted, the grant void. False when that attempt is not the current lease."""
        with self._lock:
            row = self._get(job_id)
            if row is None or row.state != LEASED or row.attempts != attempt:
                return False
            self._db.execute("UPDATE jobs SET state=?, worker=NULL, lease_deadline=NULL, not_before=0, attempts=? WHERE job_id=?",
                             (QUEUED, max(0, attempt - 1), job_id))
            self._db.execute("DELETE FROM grants WHERE job_id=? AND attempt=?", (job_id, attempt))
            self._move(row.kind, LEASED, QUEUED)
            return True

    def requeue_expired(self, now: float | None = None) -> list[str]:
        now = time.time() if now is None else now
        with self._lock:
            ids = [r[0] for r in self._db.execute("SELECT job_id FROM jobs WHERE state=? AND lease_deadline<?", (LEASED, now))]
        for j in ids:
            self.fail_attempt(j, "lease lapsed", delay_s=0.0, now=now)
        return ids

    def requeue_worker(self, worker: str, kind: str | None = None) -> list[str]:
        """Requeue the worker's leased jobs (of one kind, when given)."""
        with self._lock:
            ids = [r[0] for r in self._db.execute("SELECT job_id FROM jobs WHERE state=? AND worker=? AND kind=COALESCE(?, kind)",
                                                  (LEASED, worker, kind))]
        for j in ids:
            self.fail_attempt(j, f"worker {worker} disappeared", delay_s=0.0)
        return ids

    def release_all_leases(self) -> int:
        """On coordinator start: leases of the previous process are void; requeue them now."""
        with self._lock:
            cur = self._db.execute(
                "UPDATE jobs SET state=?, worker=NULL, lease_deadline=NULL, attempts=MAX(attempts-1, 0) WHERE state=?", (QUEUED, LEASED)
            )
            for c in self._n.values():
                c[QUEUED] += c[LEASED]
                c[LEASED] = 0
            return cur.rowcount

    def counts(self) -> dict[str, dict[str, int]]:
        """Jobs per kind and state (kept as they change: no scan)."""
        with self._lock:
            return {kind: dict(c) for kind, c in sorted(self._n.items())}

    def failures(self, limit: int | None = None) -> list[JobRow]:
        """Failed jobs in (kind, index) order, the first `limit` of them when given."""
        with self._lock:
            ids = [r[0] for r in self._db.execute("SELECT job_id FROM jobs WHERE state=? ORDER BY kind, idx LIMIT ?",
                                                  (FAILED, -1 if limit is None else limit))]
            return [r for r in (self._get(j) for j in ids) if r is not None]

    def failed(self) -> int:
        with self._lock:
            return sum(c[FAILED] for c in self._n.values())

    def unfinished(self) -> int:
        with self._lock:
            return sum(c[QUEUED] + c[LEASED] for c in self._n.values())
