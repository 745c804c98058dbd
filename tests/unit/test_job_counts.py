"""The job table keeps its counts per kind and state as jobs change (status reads them without a
scan): after any sequence of operations they equal a GROUP BY over the table, and a table
opened again on the same file counts the same."""

from __future__ import annotations

import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from factory.queue.jobs import FAILED, LEASED, QUEUED, STATES, JobTable, NewJob

KINDS = ("simulate", "render")


def scanned(t: JobTable) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for kind, state, n in t._db.execute("SELECT kind, state, COUNT(*) FROM jobs GROUP BY kind, state"):
        out.setdefault(kind, dict.fromkeys(STATES, 0))[state] = n
    return out


def job(kind: str, i: int) -> NewJob:
    return NewJob(f"{kind}-{i:03d}", kind, i, i, b"")


op = st.one_of(
    st.tuples(st.just("add"), st.sampled_from(KINDS), st.lists(st.integers(0, 5), max_size=5)),
    st.tuples(st.just("claim"), st.sampled_from(KINDS), st.integers(1, 4)),
    st.tuples(st.just("complete"), st.sampled_from(KINDS), st.integers(0, 5)),
    st.tuples(st.just("fail"), st.sampled_from(KINDS), st.integers(0, 5)),
    st.tuples(st.just("fatal"), st.sampled_from(KINDS), st.integers(0, 5)),
    st.tuples(st.just("lapse"), st.just(""), st.just(0)),
    st.tuples(st.just("worker_left"), st.sampled_from(("w0", "w1")), st.just(0)),
    st.tuples(st.just("release"), st.just(""), st.just(0)),
    st.tuples(st.just("cancel"), st.just(""), st.just(0)),
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(op, min_size=1, max_size=30), st.integers(0, 2**16))
def test_counts_follow_every_change(ops: list[tuple], seed: int) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "jobs.sqlite"
        t = JobTable(path, max_attempts=2, backoff_base_s=0.0)
        now = 1000.0
        # a table with jobs in every live state to start from; the ops then move them about
        t.add([job("simulate", k) for k in range(6)] + [job("render", k) for k in range(3)])
        t.claim_many("simulate", "w0", 5.0, 3, now=now)
        t.claim_many("render", "w1", 5.0, 2, now=now)
        for i, (name, arg, n) in enumerate(ops):
            if name == "add":  # with follow-ups through complete too: ids already queued are kept
                t.add([job(arg, k) for k in n])
            elif name == "claim":
                t.claim_many(arg, f"w{(seed + i) % 2}", 5.0, n, now=now)
            elif name == "complete":
                t.complete(f"{arg}-{n:03d}", [job("render", n)] if arg == "simulate" else [])
            elif name in ("fail", "fatal"):
                t.fail_attempt(f"{arg}-{n:03d}", "boom", fatal=name == "fatal", delay_s=0.0, now=now)
            elif name == "lapse":
                now += 10.0
                t.requeue_expired(now)
            elif name == "worker_left":
                t.requeue_worker(arg)
            elif name == "release":
                t.release_all_leases()
            else:
                t.cancel("stopped")
            assert t.counts() == scanned(t), (i, name, arg, n)
            c = scanned(t).values()
            assert t.unfinished() == sum(x[QUEUED] + x[LEASED] for x in c) and t.failed() == sum(x[FAILED] for x in c)
        counts = t.counts()
        t.close()
        again = JobTable(path)
        assert again.counts() == counts
        again.close()


def test_counts_survive_a_rolled_back_transaction(tmp_path: Path) -> None:
    """A follow-up that cannot be stored rolls the completion back: the counts say so too."""
    t = JobTable(tmp_path / "jobs.sqlite")
    t.add([job("simulate", 0)])
    t.claim("simulate", "w0", 5.0)
    bad = NewJob("render-000", "render", 0, 0, object())  # type: ignore[arg-type]  # no SQLite type
    try:
        t.complete("simulate-000", [bad])
    except Exception:  # noqa: BLE001 - the binding error is the point
        pass
    else:
        raise AssertionError("a NULL payload was stored")
    assert t.counts() == scanned(t) == {"simulate": {QUEUED: 0, LEASED: 1, "done": 0, FAILED: 0}}
