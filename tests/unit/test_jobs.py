from pathlib import Path

import pytest

from factory.queue.backoff import compute_backoff
from factory.queue.jobs import DONE, FAILED, LEASED, QUEUED, JobTable, NewJob


def _table(tmp_path: Path, **kw) -> JobTable:
    t = JobTable(tmp_path / "jobs.sqlite", **kw)
    t.add([NewJob(f"sim-{i}", "simulate", i, 100 + i, b"p%d" % i) for i in range(3)])
    return t


def test_backoff_is_exponential_and_capped():
    assert [compute_backoff(a, base_s=0.5, max_s=3.0) for a in range(6)] == [0.0, 0.5, 1.0, 2.0, 3.0, 3.0]


def test_claim_in_index_order_and_complete_once(tmp_path):
    t = _table(tmp_path)
    a = t.claim("simulate", "w1", 10, now=0)
    b = t.claim("simulate", "w2", 10, now=0)
    assert (a.job_id, b.job_id) == ("sim-0", "sim-1") and a.attempts == 1 and a.state == LEASED
    assert t.claim("render", "w1", 10, now=0) is None
    assert t.complete("sim-0", [NewJob("ren-0", "render", 0, 1, b"")]) == "ok"
    assert t.complete("sim-0", [NewJob("ren-0", "render", 0, 1, b"")]) == "duplicate"
    assert t.complete("nope") == "unknown"
    assert t.counts() == {"simulate": {QUEUED: 1, LEASED: 1, DONE: 1, FAILED: 0}, "render": {QUEUED: 1, LEASED: 0, DONE: 0, FAILED: 0}}


def test_lapsed_lease_requeues_and_renewal_prevents_it(tmp_path):
    t = _table(tmp_path)
    first = t.claim("simulate", "w1", 5, now=0)
    second = t.claim("simulate", "w2", 5, now=0)
    assert len(first.token) == len(second.token) == 16 and first.token != second.token
    assert t.renew("sim-1", "w2", 5, now=4, attempt=1, token=second.token) == "ok"
    # the worker id and attempt alone, another grant's token, or another worker's name: refused
    assert t.renew("sim-0", "w1", 5, now=4, attempt=1) == "bad_token"
    assert t.renew("sim-0", "w1", 5, now=4, attempt=1, token=second.token) == "bad_token"
    assert t.renew("sim-1", "someone-else", 5, now=4, attempt=1, token=second.token) == "bad_token"
    assert t.requeue_expired(now=6) == ["sim-0"]
    assert t.renew("sim-0", "w1", 5, now=6, attempt=1, token=first.token) == "stale"  # its grant lapsed
    assert t.get("sim-0").state == QUEUED and t.get("sim-1").state == LEASED
    again = t.claim("simulate", "w3", 5, now=6)
    assert again.job_id == "sim-0" and again.attempts == 2


def test_worker_loss_requeues_its_jobs(tmp_path):
    t = _table(tmp_path)
    t.claim("simulate", "w1", 60, now=0)
    t.claim("simulate", "w2", 60, now=0)
    assert t.requeue_worker("w1", "render") == []  # only its jobs of the kind whose token went
    assert t.requeue_worker("w1") == ["sim-0"]
    assert t.get("sim-0").state == QUEUED and t.get("sim-1").state == LEASED


def test_retries_with_backoff_then_fail(tmp_path):
    t = JobTable(tmp_path / "jobs.sqlite", max_attempts=3, backoff_base_s=1.0)
    t.add([NewJob("sim-0", "simulate", 0, 1, b"")])
    now = 100.0
    for attempt, delay in ((1, 1.0), (2, 2.0)):
        row = t.claim("simulate", "w", 10, now=now)
        assert row.attempts == attempt
        assert t.fail_attempt("sim-0", f"boom {attempt}", now=now) == QUEUED
        assert t.claim("simulate", "w", 10, now=now + delay - 0.01) is None  # backing off
        now += delay
    assert t.claim("simulate", "w", 10, now=now).attempts == 3
    assert t.fail_attempt("sim-0", "final boom", now=now) == FAILED
    assert t.get("sim-0").error == "final boom"
    assert [r.job_id for r in t.failures()] == ["sim-0"]
    assert t.claim("simulate", "w", 10, now=now + 1e6) is None


def test_fatal_fails_at_once(tmp_path):
    t = _table(tmp_path)
    t.claim("simulate", "w", 10, now=0)
    assert t.fail_attempt("sim-0", "never", fatal=True) == FAILED


def test_durable_across_reopen(tmp_path):
    t = _table(tmp_path)
    t.claim("simulate", "w", 10, now=0)
    t.complete("sim-1")
    t.close()
    t2 = JobTable(tmp_path / "jobs.sqlite")
    assert t2.release_all_leases() == 1
    assert t2.get("sim-0").state == QUEUED and t2.get("sim-0").attempts == 0
    assert t2.get("sim-1").state == DONE


@pytest.mark.parametrize("n", [1, 50])
def test_unfinished(tmp_path, n):
    t = JobTable(tmp_path / "j.sqlite")
    t.add([NewJob(f"j{i}", "noop", i, 0, b"") for i in range(n)])
    assert t.unfinished() == n


def test_claims_and_reaping_use_indexes_not_scans(tmp_path):
    """With many jobs queued a claim must not sort them all (it did, by an index on not_before
    first): the plans of the claim, the lapsed-lease and the lost-worker queries are index
    searches with no temporary sort."""
    t = _table(tmp_path)
    db = t._db
    plans = {
        "claim": ("SELECT job_id FROM jobs WHERE kind=? AND state=? AND not_before<=? ORDER BY idx LIMIT 1", ("simulate", QUEUED, 1.0)),
        "lapsed": ("SELECT job_id FROM jobs WHERE state=? AND lease_deadline<?", (LEASED, 1.0)),
        "worker": ("SELECT job_id FROM jobs WHERE state=? AND worker=? AND kind=COALESCE(?, kind)", (LEASED, "w", None)),
    }
    for name, (sql, args) in plans.items():
        plan = " ".join(str(r[-1]) for r in db.execute("EXPLAIN QUERY PLAN " + sql, args))
        assert "USING INDEX" in plan and "TEMP B-TREE" not in plan and not plan.startswith("SCAN"), f"{name}: {plan}"


def test_old_tables_get_the_new_indexes(tmp_path):
    import sqlite3

    path = tmp_path / "jobs.sqlite"
    JobTable(path).close()
    db = sqlite3.connect(path)  # a run made before: the index that sorted per claim
    db.execute("DROP INDEX jobs_claim_order")
    db.execute("CREATE INDEX jobs_claim ON jobs(kind, state, not_before, idx)")
    db.commit()
    db.close()
    t = JobTable(path)
    names = {r[0] for r in t._db.execute("SELECT name FROM sqlite_master WHERE type='index'")}
    assert "jobs_claim" not in names and {"jobs_claim_order", "jobs_lease", "jobs_worker"} <= names


def test_claim_many_equals_claims_one_by_one(tmp_path):
    a, b = JobTable(tmp_path / "a.sqlite"), JobTable(tmp_path / "b.sqlite")
    for t in (a, b):
        t.add([NewJob(f"r-{i}", "render", i, i, b"") for i in (4, 0, 3, 1, 2)])
    many = a.claim_many("render", "w", 30.0, 3, now=100.0)
    ones = [b.claim("render", "w", 30.0, now=100.0) for _ in range(3)]
    assert [r.job_id for r in many] == [r.job_id for r in ones] == ["r-0", "r-1", "r-2"]
    assert all(a.granted(r.job_id, "w", 1, r.token) and a.get(r.job_id).state == LEASED for r in many)
    assert not any(a.granted(r.job_id, "w", 1, o.token) for r, o in zip(many, ones))  # a token is the grant's own
    assert [r.job_id for r in a.claim_many("render", "w", 30.0, 10, now=100.0)] == ["r-3", "r-4"]
    assert a.claim_many("render", "w", 30.0, 10, now=100.0) == []
