"""The coordinator's services one by one, over a real JobTable and ShardWriter in tmp_path and
without a zenoh session: queries and samples are small stand-ins carrying real zenoh payloads."""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import table_config

from factory.coordinator import MAX_JOBS_PER_CLAIM, Coordinator, CoordinatorStats
from factory.coordinator.admin import AdminService
from factory.coordinator.asset_service import AssetHandler
from factory.coordinator.claims import ClaimService
from factory.coordinator.common import Fleet, Rejections, RunState
from factory.coordinator.liveness import LivenessService
from factory.coordinator.results import ResultService
from factory.coordinator.status import StatusService
from factory.coordinator.store_service import StoreReadService, serve_queries
from factory.errors import ConfigError
from factory.pipelines.base import Accepted
from factory.pipelines.generate import GeneratePipeline, NoopPipeline
from factory.queue import keys
from factory.queue.blobs import AssetService
from factory.queue.jobs import DONE, FAILED, LEASED, QUEUED, JobTable, NewJob
from factory.scene.load import parse_config
from factory.store.reader import iter_messages
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm

RUN = "r"
KIND = "noop"


class Query:
    """What the services use of a zenoh.Query (or Sample): key, payload, replies, drop."""

    def __init__(self, key: str, payload: bytes | None = None, kind: Any = None) -> None:
        self.key_expr = key
        self.payload = None if payload is None else zenoh.ZBytes(payload)
        self.kind = kind
        self.replies: list[bytes] = []
        self.errors: list[bytes] = []
        self.dropped = False

    def reply(self, key: str, data: bytes) -> None:
        assert str(key) == self.key_expr
        self.replies.append(bytes(data))

    def reply_err(self, data: bytes) -> None:
        self.errors.append(bytes(data))

    def drop(self) -> None:
        self.dropped = True


class Queryable:
    """A FIFO of queries; recv() raises once it is empty, as a closed zenoh queryable does."""

    def __init__(self, queries: list[Query]) -> None:
        self.queries = list(queries)

    def recv(self) -> Query:
        if not self.queries:
            raise RuntimeError("closed")
        return self.queries.pop(0)

    def try_recv(self) -> Query | None:
        return self.queries.pop(0) if self.queries else None


class Services:
    """The services wired as Coordinator wires them, over one table and one writer."""

    def __init__(self, folder: Path, pipeline: Any = None, *, n: int = 5, lease_s: float = 10.0, max_attempts: int = 3) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.pipeline = pipeline or NoopPipeline(n)
        self.table = JobTable(folder / "jobs.sqlite", max_attempts=max_attempts, backoff_base_s=0.0)
        self.table.add(self.pipeline.initial_jobs())
        self.writer = ShardWriter(folder, metadata={})
        self.stats = CoordinatorStats()
        self.state = RunState(self.table)
        self.fleet = Fleet()
        self.lock = threading.Lock()
        reject = Rejections(self.stats).reject
        self.claims = ClaimService(self.table, self.pipeline, RUN, lease_s=lease_s, fleet=self.fleet, state=self.state,
                                   reject=reject)
        self.liveness = LivenessService(self.table, lease_s=lease_s, fleet=self.fleet, stats=self.stats, state=self.state,
                                        writer=self.writer, store_lock=self.lock, reject=reject)
        self.results = ResultService(self.table, self.pipeline, writer=self.writer, store_lock=self.lock, stats=self.stats,
                                     state=self.state, reject=reject, next_jobs=self.claims.claim_for,
                                     max_payload_bytes=1 << 20)
        self.status = StatusService(RUN, self.table, self.stats, fleet=self.fleet, assets=AssetService(), refusals_file=None,
                                    state=self.state)
        self.admin = AdminService(RUN, self.table, record_failed=self.liveness.record_failed, reject=reject)

    def live(self, worker: str, kind: str = KIND) -> None:
        self.liveness.on_alive(Query(keys.alive(RUN, kind, worker), kind=zenoh.SampleKind.PUT))

    def stored(self, topics: set[str]) -> list[Any]:
        self.writer.finish()
        return [m.message for m in iter_messages(self.folder, topics)]

    def close(self) -> None:
        self.writer.finish()
        self.table.close()


@pytest.fixture
def sv(tmp_path: Path) -> Any:
    s = Services(tmp_path / "run")
    yield s
    s.close()


CLAIMANT = b"s" * 32  # the claimant secret of the tests' claim queries


def claim_query(worker: str, kind: str = KIND, key_kind: str | None = None, max_jobs: int = 0, claimant: bytes = CLAIMANT) -> Query:
    req = pbm.ClaimRequest(worker_id=worker, kind=kind, max_jobs=max_jobs, claimant=claimant)
    return Query(keys.claim(RUN, key_kind or kind), req.SerializeToString())


def result_query(job: pbm.Job | str, worker: str, attempt: int = 1, status: Any = pbm.Result.OK, **kw: Any) -> Query:
    """A Result for the job; with the job's own grant token unless `grant_token` says otherwise."""
    job_id = job if isinstance(job, str) else job.job_id
    kw.setdefault("grant_token", b"" if isinstance(job, str) else job.grant_token)
    res = pbm.Result(job_id=job_id, worker_id=worker, attempt=attempt, status=status, **kw)
    return Query(keys.result(RUN, job_id), res.SerializeToString())


def ack_of(q: Query) -> pbm.ResultAck:
    assert q.dropped and len(q.replies) == 1
    return pbm.ResultAck.FromString(q.replies[0])


# ---------------------------------------------------------------- admin
def test_cancel_fails_every_unfinished_job_and_the_run_takes_no_more(sv: Services) -> None:
    sv.live("w")
    first = sv.claims.claim_for("w", KIND).job
    sv.results.answer([result_query(first, "w")])  # one job done before the cancel
    held = sv.claims.claim_for("w", KIND).job  # one leased while the run is cancelled
    q = Query(keys.admin(RUN, "cancel"), json.dumps({"run": RUN, "reason": "wrong config", "by": "ops"}).encode())
    sv.admin.on_cancel(q)
    out = json.loads(q.replies[0])
    assert out == {"run": RUN, "cancelled": 4, "reason": "cancelled by ops: wrong config", "already": False}
    counts = sv.table.counts()[KIND]
    assert (counts["done"], counts["failed"], counts["queued"], counts["leased"]) == (1, 4, 0, 0)
    # the holder's late result is refused; nothing new is queued, claims say the run is done
    late = result_query(held, "w")
    sv.results.answer([late])
    assert not ack_of(late).accepted and ack_of(late).reason == "job already failed"
    sv.table.add([NewJob("noop-000099", KIND, 99, 0, b"")])
    assert sv.table.get("noop-000099") is None
    assert sv.claims.claim_for("w", KIND).reason == "done"
    st = sv.status.status()
    assert st["done"] and st["cancelled"] == "cancelled by ops: wrong config" and st["failed"] == 4
    assert all(f["error"] == "cancelled by ops: wrong config" for f in st["failures"])
    # a second cancel changes nothing; each cancelled job has its /failures record
    again = Query(keys.admin(RUN, "cancel"), json.dumps({"run": RUN}).encode())
    sv.admin.on_cancel(again)
    assert json.loads(again.replies[0]) == {"run": RUN, "cancelled": 0, "reason": "already cancelled by ops: wrong config",
                                            "already": True}
    assert sorted(f.job_id for f in sv.stored({"/failures"})) == [f"{KIND}-{i:06d}" for i in range(1, 5)]


def test_malformed_cancel_requests_are_refused_and_counted(sv: Services) -> None:
    ok = json.dumps({"run": RUN}).encode()
    for key, payload, reason in ((None, b"\xff", "admin_malformed"), (None, b"[1]", "admin_malformed"),
                                 (None, b'{"run": "r", "reason": 3}', "admin_malformed"),
                                 (None, b"{}", "admin_malformed"), (None, b'{"run": "other"}', "admin_malformed"),
                                 (None, b"x" * 5000, "admin_oversized"),
                                 # a wildcard query that meets the queryable (e.g. factory/v1/**) cancels nothing
                                 (f"{keys.PREFIX}/{RUN}/**", ok, "admin_wildcard"), (f"{keys.PREFIX}/*/admin/cancel", ok, "admin_wildcard")):
        before = sv.stats.rejected[reason]
        q = Query(key or keys.admin(RUN, "cancel"), payload)
        sv.admin.on_cancel(q)
        assert q.errors and not q.replies and sv.stats.rejected[reason] == before + 1, payload[:10]
    assert sv.stats.rejected == {"admin_malformed": 5, "admin_oversized": 1, "admin_wildcard": 2}
    assert sv.table.cancelled() is None and sv.table.counts()[KIND]["queued"] == 5


def test_status_lists_a_bounded_number_of_failures_and_counts_them_all(tmp_path: Path) -> None:
    from factory.coordinator.status import MAX_LISTED

    sv = Services(tmp_path / "run", n=MAX_LISTED + 30)
    sv.admin.cancel("load test")
    st = sv.status.status()
    assert len(st["failures"]) == MAX_LISTED and st["failed"] == MAX_LISTED + 30
    assert st["failures"][0]["job_id"] == f"{KIND}-000000"
    sv.close()


# ---------------------------------------------------------------- claims
def test_claims_hand_jobs_in_index_order_up_to_the_bound(tmp_path: Path) -> None:
    sv = Services(tmp_path / "run", n=0)
    sv.table.add([NewJob(f"{KIND}-{i:06d}", KIND, i, i, b"p%d" % i) for i in (7, 2, 100, 0, 5)])  # added out of order
    sv.table.add([NewJob(f"{KIND}-{i:06d}", KIND, i, i, b"") for i in range(200, 300)])
    sv.live("w")
    sv.live("v")
    reply = sv.claims.claim_for("w", KIND, 3)
    jobs = [reply.job, *reply.more]
    assert reply.has_job and reply.run == RUN
    assert [j.index for j in jobs] == [0, 2, 5] and [j.payload for j in jobs] == [b"p0", b"p2", b"p5"]
    assert all(j.attempt == 1 and j.lease_s == 10.0 and j.kind == KIND and j.run == RUN for j in jobs)
    assert sv.fleet.workers() == {"w": {KIND}, "v": {KIND}}
    big = sv.claims.claim_for("v", KIND, 10_000)
    assert 1 + len(big.more) == MAX_JOBS_PER_CLAIM and big.job.index == 7
    assert sv.table.counts()[KIND][LEASED] == 3 + MAX_JOBS_PER_CLAIM
    sv.live("u")
    none_asked = sv.claims.claim_for("u", KIND, 0)  # at least one
    assert none_asked.has_job and not none_asked.more
    sv.close()


def test_a_claim_hands_again_the_jobs_still_leased_to_the_asker(sv: Services) -> None:
    sv.live("w")
    sv.live("v")
    first = sv.claims.claim_for("w", KIND, 2)
    held = [first.job.job_id] + [j.job_id for j in first.more]
    sv.claims.claim_for("v", KIND, 1)
    again = sv.claims.claim_for("w", KIND, 4)  # the reply was lost: the same jobs, the same attempt, nothing new
    assert [again.job.job_id] + [j.job_id for j in again.more] == held
    assert [again.job.attempt] + [j.attempt for j in again.more] == [1, 1]
    assert sv.table.counts()[KIND][LEASED] == 3
    one = sv.claims.claim_for("w", KIND, 1)
    assert one.job.job_id == held[0] and not one.more
    sv.table.complete(held[0])
    sv.table.complete(held[1])
    fresh = sv.claims.claim_for("w", KIND, 1)
    assert fresh.job.job_id not in held and fresh.job.attempt == 1


def test_redelivery_renews_the_lease(tmp_path: Path) -> None:
    sv = Services(tmp_path / "run", lease_s=5.0)
    sv.live("w")
    t0 = time.time()
    sv.table.claim_many(KIND, "w", 5.0, 1, now=t0 - 100)  # a lease that would have lapsed long ago
    reply = sv.claims.claim_for("w", KIND, 1)
    assert reply.job.job_id == f"{KIND}-000000" and reply.job.attempt == 1
    assert sv.liveness.requeue_lapsed() == []
    assert sv.liveness.requeue_lapsed(now=time.time() + 6) == [f"{KIND}-000000"]
    sv.close()


def test_claims_need_liveliness_a_known_kind_and_a_running_store(sv: Services) -> None:
    assert sv.claims.claim_for("w", KIND).reason == "no-liveliness"
    assert sv.table.counts()[KIND][LEASED] == 0
    sv.live("w", "render")
    assert sv.claims.claim_for("w", KIND).reason == "no-liveliness"  # its token is for another kind
    assert sv.claims.claim_for("w", "render").reason == f"no render jobs in run {RUN}"
    sv.live("w")
    sv.state.halt("the store failed: disk full")
    assert sv.claims.claim_for("w", KIND).reason == "stopped: the store failed: disk full"
    sv.state.stopped = None
    while (reply := sv.claims.claim_for("w", KIND, 64)).has_job:
        for job in [reply.job, *reply.more]:
            sv.table.complete(job.job_id)
    assert reply.reason == "done" and sv.claims.claim_for("w", "render").reason == "done"


def test_claim_requests_are_checked_and_refusals_counted(sv: Services) -> None:
    sv.live("w")
    assert sv.claims.claim(Query(keys.claim(RUN, KIND), b"x" * 5000)).reason == "claim payload too large"
    assert sv.claims.claim(Query(keys.claim(RUN, KIND), b"\xff\xff")).reason == "claim payload is not a ClaimRequest"
    assert sv.claims.claim(claim_query("w", key_kind="render")).reason == "ClaimRequest needs worker_id and the kind of its key"
    assert sv.claims.claim(claim_query("")).reason == "ClaimRequest needs worker_id and the kind of its key"
    assert sv.claims.claim(claim_query("w\n")).reason == "ClaimRequest needs worker_id and the kind of its key"
    assert sv.stats.rejected == {"claim_oversized": 1, "claim_malformed": 4}
    assert sv.claims.claim(claim_query("w")).has_job


def test_the_claim_thread_answers_and_drops_every_query(sv: Services) -> None:
    sv.live("w")
    queries = [claim_query("w"), Query(keys.claim(RUN, KIND), b"\xff\xff"), claim_query("nobody")]
    sv.claims.serve(Queryable(queries), threading.Event())  # returns once the queryable is closed
    replies = [pbm.ClaimReply.FromString(q.replies[0]) for q in queries]
    assert all(q.dropped for q in queries)
    assert replies[0].has_job and replies[1].reason == "claim payload is not a ClaimRequest" and replies[2].reason == "no-liveliness"


# ---------------------------------------------------------------- liveness
def test_only_the_grant_token_renews_a_lease(tmp_path: Path) -> None:
    sv = Services(tmp_path / "run", lease_s=10.0)
    old = time.time() - 100
    a, b, c = sv.table.claim_many(KIND, "w", 10.0, 3, now=old)  # three leases lapsed
    forged = [pbm.Lease(job_id=b.job_id, worker_id="w", attempt=1),  # the holder's id and attempt, no token
              pbm.Lease(job_id=b.job_id, worker_id="w", attempt=1, grant_token=a.token),  # another grant's token
              pbm.Lease(job_id=c.job_id, worker_id="mallory", attempt=1, grant_token=c.token)]  # another name
    for lease in [pbm.Lease(job_id=a.job_id, worker_id="w", attempt=1, grant_token=a.token), *forged]:
        sv.liveness.on_lease(Query(keys.lease(RUN, lease.job_id), lease.SerializeToString()))
    assert sv.liveness.requeue_lapsed() == [b.job_id, c.job_id]
    assert sv.table.get(a.job_id).state == LEASED and sv.table.get(b.job_id).state == QUEUED
    assert sv.stats.rejected == {"lease_bad_token": 3}
    # the lapsed grant's own token no longer renews anything: counted as stale
    sv.liveness.on_lease(Query(keys.lease(RUN, b.job_id),
                               pbm.Lease(job_id=b.job_id, worker_id="w", attempt=1, grant_token=b.token).SerializeToString()))
    assert sv.stats.rejected == {"lease_bad_token": 3, "lease_stale": 1} and sv.table.get(b.job_id).state == QUEUED
    assert sv.stored({"/failures"}) == []  # requeued, not failed: nothing recorded
    sv.close()


def test_malformed_leases_are_refused_and_counted(sv: Services) -> None:
    row = sv.table.claim(KIND, "w", 10.0, now=time.time() - 100)
    lease = pbm.Lease(job_id=row.job_id, worker_id="w").SerializeToString()
    sv.liveness.on_lease(Query(keys.lease(RUN, row.job_id), b"x" * 2000))
    sv.liveness.on_lease(Query(keys.lease(RUN, row.job_id), b"\xff\xff"))
    sv.liveness.on_lease(Query(keys.lease(RUN, "another-job"), lease))
    assert sv.stats.rejected == {"lease_oversized": 1, "lease_malformed": 2}
    assert sv.liveness.requeue_lapsed() == [row.job_id]  # none of them renewed it


def test_a_lapsed_lease_on_the_last_attempt_fails_and_is_recorded(tmp_path: Path) -> None:
    sv = Services(tmp_path / "run", max_attempts=1)
    row = sv.table.claim(KIND, "w", 1.0, now=0.0)
    assert sv.liveness.requeue_lapsed(now=2.0) == [row.job_id]
    assert sv.table.get(row.job_id).state == FAILED
    (failure,) = sv.stored({"/failures"})
    assert (failure.job_id, failure.kind, failure.attempts, failure.error) == (row.job_id, KIND, 1, "lease lapsed")
    sv.close()


def test_liveliness_tracks_workers_and_a_delete_requeues_only_that_kind(sv: Services) -> None:
    sv.table.add([NewJob("render-000000", "render", 0, 0, b"")])
    sv.live("w")
    sv.live("w", "render")
    sv.live("v")
    assert sv.fleet.alive() == {("w", KIND), ("w", "render"), ("v", KIND)}
    assert sv.fleet.workers() == {"w": {KIND, "render"}, "v": {KIND}}
    mine = sv.claims.claim_for("w", KIND).job.job_id
    theirs = sv.claims.claim_for("v", KIND).job.job_id
    render = sv.table.claim("render", "w", 10.0).job_id  # a kind this pipeline does not hand out
    sv.liveness.on_alive(Query(keys.alive(RUN, KIND, "w"), kind=zenoh.SampleKind.DELETE))
    assert sv.fleet.alive() == {("w", "render"), ("v", KIND)} and sv.fleet.workers() == {"w": {"render"}, "v": {KIND}}
    assert sv.table.get(mine).state == QUEUED and sv.table.get(mine).attempts == 1
    assert sv.table.get(theirs).state == LEASED and sv.table.get(render).state == LEASED
    sv.liveness.on_alive(Query(keys.alive(RUN, "render", "w"), kind=zenoh.SampleKind.DELETE))
    assert "w" not in sv.fleet.workers() and sv.table.get(render).state == QUEUED


# ---------------------------------------------------------------- results
class StoringPipeline(NoopPipeline):
    """A job's output is one message on /out (so results are written and fsynced)."""

    def accept(self, row: Any, payload: bytes) -> Accepted:
        return Accepted([("/out", pbm.SceneState(scene_index=row.index))], row.index + 1, [], images=1)


def test_malformed_results_are_refused_and_counted(sv: Services) -> None:
    sv.live("w")
    job = sv.claims.claim_for("w", KIND).job
    queries = [Query(keys.result(RUN, job.job_id), b"\xff\xff"),
               result_query(job, ""),
               Query(keys.result(RUN, "other-job"), pbm.Result(job_id=job.job_id, worker_id="w", attempt=1).SerializeToString()),
               Query(keys.result(RUN, keys.RESULT_BATCH), pbm.ResultBatch().SerializeToString()),
               result_query("nope", "w")]
    sv.results.answer(queries)
    acks = [ack_of(q) for q in queries]
    assert [a.reason for a in acks] == ["payload is not a Result", "Result.job_id must match the key and name its worker",
                                        "Result.job_id must match the key and name its worker",
                                        f"a ResultBatch holds 1 to {MAX_JOBS_PER_CLAIM} results", "unknown job"]
    assert not any(a.accepted for a in acks)
    assert sv.stats.rejected == {"result_malformed": 4, "result_unknown_job": 1}
    assert sv.table.get(job.job_id).state == LEASED


def test_a_result_without_its_grant_token_is_refused_and_counted(sv: Services) -> None:
    sv.live("w")
    job = sv.claims.claim_for("w", KIND).job
    forged = b"\x00" * 16
    queries = [result_query(job, "mallory"),  # the token, another name
               result_query(job, "w", grant_token=b""),  # the holder's name and attempt, no token
               result_query(job, "w", grant_token=forged, status=pbm.Result.FATAL, error="boom"),
               result_query(job, "w", attempt=2, status=pbm.Result.ERROR, error="stale"),  # an attempt never granted
               result_query(job, "w", grant_token=forged, status=pbm.Result.RELEASE)]
    sv.results.answer(queries)
    acks = [ack_of(q) for q in queries]
    assert {a.reason for a in acks} == {"no grant of this attempt to this worker has this token"}
    assert not any(a.accepted for a in acks) and sv.stats.rejected == {"result_bad_token": 5}
    row = sv.table.get(job.job_id)
    assert (row.state, row.worker, row.attempts) == (LEASED, "w", 1)
    ok = result_query(job, "w")
    sv.results.answer([ok])
    assert ack_of(ok).accepted and sv.table.get(job.job_id).state == DONE
    # a forged result for a job that is done is counted too, and changes nothing
    again = result_query(job, "w", grant_token=forged)
    sv.results.answer([again])
    assert not ack_of(again).accepted and sv.stats.rejected == {"result_bad_token": 6}


def test_a_lapsed_grant_may_deliver_its_result_but_not_fail_the_new_holder(tmp_path: Path) -> None:
    sv = Services(tmp_path / "run", StoringPipeline(2), lease_s=1.0)
    sv.live("w")
    sv.live("v")
    first = _lapsed_grant(sv, "w")
    assert sv.liveness.requeue_lapsed() == [first.job_id]
    second = sv.claims.claim_for("v", KIND).job
    assert (second.job_id, second.attempt) == (first.job_id, 2) and second.grant_token != first.grant_token
    stale = result_query(first, "w", status=pbm.Result.ERROR, error="late")
    sv.results.answer([stale])
    assert ack_of(stale).reason == "only the current lease holder may report a failure"
    assert sv.stats.rejected == {"result_not_holder": 1} and sv.table.get(first.job_id).state == LEASED
    late = result_query(first, "w")  # the lapsed grant's OK result: the job's first completed one, kept
    sv.results.answer([late])
    assert ack_of(late).accepted and sv.table.get(first.job_id).state == DONE
    dup = result_query(second, "v", attempt=2)
    sv.results.answer([dup])
    assert ack_of(dup).accepted and ack_of(dup).duplicate
    assert [(p.worker_id, p.attempt) for p in sv.stored({"/provenance"})] == [("w", 1)]
    sv.close()


def _lapsed_grant(sv: Services, worker: str) -> pbm.Job:
    """The first queued job granted to `worker` long ago (its lease has lapsed), as its Job."""
    row = sv.table.claim(KIND, worker, 1.0, now=time.time() - 100)
    return pbm.Job(job_id=row.job_id, run=RUN, kind=KIND, attempt=row.attempts, grant_token=row.token)


class MalformedPipeline(NoopPipeline):
    """Every output is malformed (a handler's bytes the pipeline cannot decode)."""

    def accept(self, row: Any, payload: bytes) -> Accepted:
        from factory.errors import DecodeError

        raise DecodeError(f"{row.job_id}: not a SceneState")


def test_a_stale_malformed_result_costs_the_holder_nothing_and_the_holders_last_is_recorded(tmp_path: Path) -> None:
    sv = Services(tmp_path / "run", MalformedPipeline(1), lease_s=1.0, max_attempts=2)
    sv.live("w")
    sv.live("v")
    first = _lapsed_grant(sv, "w")
    sv.liveness.requeue_lapsed()
    second = sv.claims.claim_for("v", KIND).job  # attempt 2 of 2, held by v
    stale = result_query(first, "w")
    sv.results.answer([stale])
    assert not ack_of(stale).accepted and ack_of(stale).reason.startswith("malformed output")
    row = sv.table.get(first.job_id)
    assert (row.state, row.worker, row.attempts) == (LEASED, "v", 2)  # the holder's attempt untouched
    mine = result_query(second, "v", attempt=2)  # the holder's own malformed result, on its last attempt
    sv.results.answer([mine])
    assert sv.table.get(first.job_id).state == FAILED
    (failure,) = sv.stored({"/failures"})
    assert failure.job_id == first.job_id and failure.attempts == 2 and "malformed result from v" in failure.error
    sv.close()


def test_a_released_job_is_queued_again_without_counting_an_attempt(tmp_path: Path) -> None:
    """A worker that stops gives back its unstarted jobs: three scale-downs in a row do not fail
    a job whose every attempt would otherwise be spent (max_attempts=3)."""
    sv = Services(tmp_path / "run", n=1, max_attempts=3)
    for k in range(4):
        sv.live(f"w{k}")
        job = sv.claims.claim_for(f"w{k}", KIND).job
        assert job.attempt == 1
        q = result_query(job, f"w{k}", status=pbm.Result.RELEASE)
        sv.results.answer([q])
        assert ack_of(q).accepted and ack_of(q).reason == "released"
        row = sv.table.get(job.job_id)
        assert (row.state, row.attempts, row.worker) == (QUEUED, 0, None)
        again = result_query(job, f"w{k}", status=pbm.Result.RELEASE)  # the released grant is void
        sv.results.answer([again])
        assert not ack_of(again).accepted
    last = sv.claims.claim_for("w0", KIND).job
    ok = result_query(last, "w0")
    sv.results.answer([ok])
    assert ack_of(ok).accepted and sv.table.get(last.job_id).state == DONE and sv.stored({"/failures"}) == []
    assert sv.stats.released == 4 and sv.status.status()["released"] == 4
    sv.close()


def test_a_lost_claim_reply_is_handed_again_only_to_the_session_that_claimed(sv: Services) -> None:
    sv.live("w")
    mine = pbm.ClaimReply.FromString(_claim_reply(sv, claim_query("w", claimant=b"a" * 32))).job
    # another session naming the same worker id (it read the id somewhere) gets none of them
    other = pbm.ClaimReply.FromString(_claim_reply(sv, claim_query("w", claimant=b"b" * 32)))
    assert not other.has_job and sv.stats.rejected == {"claim_foreign_session": 1}
    again = pbm.ClaimReply.FromString(_claim_reply(sv, claim_query("w", claimant=b"a" * 32))).job
    assert again.job_id == mine.job_id and again.attempt == 1 and again.grant_token != mine.grant_token
    # the reply that was lost carried a token nobody may use now; the new one works
    old, new = result_query(mine, "w"), result_query(again, "w")
    sv.results.answer([old, new])
    assert not ack_of(old).accepted and ack_of(new).accepted
    short = sv.claims.claim(claim_query("w", claimant=b"x" * 8))
    assert not short.has_job and "claimant secret" in short.reason and sv.stats.rejected["claim_no_claimant"] == 1


def _claim_reply(sv: Services, q: Query) -> bytes:
    return sv.claims.claim(q).SerializeToString()


def test_results_are_stored_with_one_fsync_per_batch_and_ack_the_next_jobs(tmp_path: Path, monkeypatch: Any) -> None:
    sv = Services(tmp_path / "run", StoringPipeline(4))
    sv.live("w")
    reply = sv.claims.claim_for("w", KIND, 2)
    jobs = [reply.job, *reply.more]
    commits = []
    real_commit = sv.writer.commit
    monkeypatch.setattr(sv.writer, "commit", lambda: (commits.append(sv.writer.dirty), real_commit()))
    queries = [result_query(jobs[0], "w", duration_s=0.5), result_query(jobs[1], "w", next_kind=KIND, next_max_jobs=2),
               result_query(jobs[1], "w")]  # the same job twice in one batch
    sv.results.answer(queries)
    assert commits == [True]
    acks = [ack_of(q) for q in queries]
    assert acks[0].accepted and not acks[0].next.has_job
    assert acks[1].accepted and [acks[1].next.job.index] + [j.index for j in acks[1].next.more] == [2, 3]
    assert acks[2].accepted and acks[2].duplicate and acks[2].reason == "already done"
    assert [sv.table.get(j.job_id).state for j in jobs] == [DONE, DONE] and sv.stats.images == 2
    assert [m.scene_index for m in sv.stored({"/out"})] == [0, 1]
    prov = [(p.job_id, p.worker_id, p.attempt) for p in sv.stored({"/provenance"})]
    assert prov == [(jobs[0].job_id, "w", 1), (jobs[1].job_id, "w", 1)]
    sv.close()


def test_a_result_batch_gets_one_ack_per_result_and_the_holders_failure_counts(sv: Services) -> None:
    sv.live("w")
    reply = sv.claims.claim_for("w", KIND, 2)
    a, b = reply.job, reply.more[0]
    batch = pbm.ResultBatch(results=[pbm.Result(job_id=a.job_id, worker_id="w", attempt=1, grant_token=a.grant_token),
                                     pbm.Result(job_id=b.job_id, worker_id="w", attempt=1, status=pbm.Result.FATAL, error="x\nboom",
                                                next_kind=KIND, grant_token=b.grant_token)])
    q = Query(keys.result(RUN, keys.RESULT_BATCH), batch.SerializeToString())
    sv.results.answer([q])
    back = pbm.ResultBatchAck.FromString(q.replies[0])
    assert [(x.accepted, x.reason) for x in back.acks] == [(True, ""), (True, FAILED)]
    assert back.next.has_job and back.next.job.index == 2
    assert sv.table.get(a.job_id).state == DONE and sv.table.get(b.job_id).state == FAILED
    (failure,) = sv.stored({"/failures"})
    assert (failure.job_id, failure.error) == (b.job_id, "x\nboom")


def test_the_benchmark_noop_pipeline_can_store_a_small_artifact_per_result(tmp_path: Path) -> None:
    """bench_factory's dispatch with MCAP writes: each accepted no-op result stores one SceneState
    of six poses (about a simulate result) and its provenance; without `store`, nothing."""
    for store in (True, False):
        sv = Services(tmp_path / f"run-{store}", NoopPipeline(3, store=store))
        sv.live("w")
        reply = sv.claims.claim_for("w", KIND, 3)
        queries = [result_query(j, "w") for j in [reply.job, *reply.more]]
        sv.results.answer(queries)
        assert all(ack_of(q).accepted for q in queries)
        scenes = sv.stored({"/scene_state"})
        if store:
            assert [m.scene_index for m in scenes] == [0, 1, 2] and {len(m.objects) for m in scenes} == {6}
            assert 300 < scenes[0].ByteSize() < 2000 and len(sv.stored({"/provenance"})) == 3
        else:
            assert scenes == [] and sv.stored({"/provenance"}) == []
        assert sv.pipeline.restart_spec() == {"pipeline": "noop", "n": 3, "store": store}
        sv.close()


def test_a_stopped_coordinator_accepts_no_result(sv: Services) -> None:
    sv.live("w")
    job = sv.claims.claim_for("w", KIND).job
    sv.state.halt("the store failed: disk full")
    sv.state.halt("a later reason is not kept")
    q = result_query(job, "w")
    sv.results.answer([q])
    assert ack_of(q).reason == "coordinator stopped: the store failed: disk full" and not ack_of(q).accepted
    assert sv.table.get(job.job_id).state == LEASED


def test_the_result_thread_takes_what_arrived_as_one_batch(sv: Services) -> None:
    sv.live("w")
    reply = sv.claims.claim_for("w", KIND, 3)
    queries = [result_query(j, "w") for j in [reply.job, *reply.more]]
    batches = []
    real_answer = sv.results.answer
    sv.results.answer = lambda batch: (batches.append(len(batch)), real_answer(batch))  # type: ignore[method-assign]
    sv.results.serve(Queryable(queries), threading.Event())
    assert batches == [3] and all(ack_of(q).accepted for q in queries)


# ---------------------------------------------------------------- status, assets, store reads
def test_status_counts_and_unserved_kinds(sv: Services) -> None:
    sv.table.add([NewJob("render-000000", "render", 0, 0, b""), NewJob("train-000000", "train", 0, 0, b"")])
    assert sv.status.unserved_kinds() == ["noop", "render", "train"]
    sv.live("w")
    sv.live("v", "render")
    sv.claims.claim_for("w", KIND, 2)
    assert sv.status.unserved_kinds() == ["train"]
    st = sv.status.status()
    assert st["run"] == RUN and st["counts"] == sv.table.counts()
    assert st["counts"][KIND] == {QUEUED: 3, LEASED: 2, DONE: 0, FAILED: 0}
    assert st["workers"] == {"v": ["render"], "w": [KIND]} and st["unserved_kinds"] == ["train"]
    assert (st["stopped"], st["done"], st["images"], st["rejected"], st["failures"]) == (None, False, 0, {}, [])
    assert list(st) == ["run", "counts", "workers", "images", "images_per_s", "images_per_s_steady", "rejected",
                        "reaper_errors", "released", "refused",
                        "assets", "failures", "failed", "unserved_kinds", "stopped", "cancelled", "done"]
    sv.state.halt("why")
    q = Query(keys.status(RUN))
    sv.status.on_status(q)
    assert json.loads(q.replies[0])["stopped"] == "why"


def test_assets_are_served_by_sha_and_refusals_counted(tmp_path: Path) -> None:
    f = tmp_path / "mesh.obj"
    f.write_bytes(b"v 0 0 0\n")
    sha = hashlib.sha256(f.read_bytes()).hexdigest()
    service = AssetService()
    service.paths[sha] = f
    stats = CoordinatorStats()
    handler = AssetHandler(service, stats, Rejections(stats).reject)
    ok, unknown = Query(f"factory/v1/{RUN}/asset/{sha}"), Query(f"factory/v1/{RUN}/asset/{'0' * 64}")
    handler.on_asset(ok)
    handler.on_asset(unknown)
    assert ok.replies == [b"v 0 0 0\n"] and (stats.assets_served, stats.asset_bytes) == (1, 8)
    assert unknown.errors == [b"no such asset in this run"]
    f.write_bytes(b"changed")
    changed = Query(f"factory/v1/{RUN}/asset/{sha}")
    handler.on_asset(changed)
    assert changed.errors and b"changed on disk" in changed.errors[0]
    assert stats.rejected == {"asset_unknown": 1, "asset_unreadable": 1} and stats.assets_served == 1


def test_store_reads_answer_each_query_and_name_what_they_serve(tmp_path: Path) -> None:
    (tmp_path / "other").mkdir()
    reads = StoreReadService(RUN, tmp_path, ["duck"], {"other": tmp_path / "other"})
    assert [name for name, _ in reads.readers()] == [RUN, "other"]
    bad, ckpt = Query(keys.store_read(RUN, "nonsense")), Query(keys.store_read(RUN, "checkpoint"))
    stats = CoordinatorStats()
    serve_queries(Queryable([bad, ckpt]), Rejections(stats).guard("store", reads.on_store_read), threading.Event())
    assert bad.dropped and ckpt.dropped and not bad.replies and not ckpt.replies
    assert bad.errors == [b"store/read/index, store/read/scene/<scene>, store/read/scenes/<first>/<last>, "
                          b"store/read/sample/<scene>/<view>, store/read/checkpoint or store/read/checkpoint/digest"]
    assert ckpt.errors == [f"run {tmp_path.name} holds no checkpoint".encode()]
    digest = Query(keys.store_read(RUN, "checkpoint", "digest"))
    reads.on_store_read(digest)
    assert digest.errors == [f"run {tmp_path.name} holds no checkpoint".encode()] and not digest.replies
    stop = threading.Event()
    stop.set()
    late = Query(keys.store_read(RUN, "index"))
    serve_queries(Queryable([late]), reads.on_store_read, stop)
    assert not late.dropped  # a stopped service takes no query


def test_store_reads_many_scenes_a_request_and_say_where_to_go_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """store/read/scenes/<first>/<last>: the stored views of a range of scenes in one reply, cut
    after the scene that passes the byte bound (never before the first), with `next_scene` where
    the next request starts; an empty or reversed range is an error reply."""
    from test_store_index import write_scene

    from factory.coordinator import store_service
    from factory.store.dataset import read_views

    w = ShardWriter(tmp_path, metadata={})
    for s in (0, 1, 2, 4, 5, 9):
        write_scene(w, s, views=2)
    reads = StoreReadService(RUN, tmp_path, ["duck"], {})

    def ask(*parts: str) -> Query:
        q = Query(keys.store_read(RUN, *parts))
        reads.on_store_read(q)
        return q

    whole = pbm.StoredViews.FromString(ask("scenes", "1", "5").replies[0])
    assert [(v.labels.scene_index, v.view_index) for v in whole.views] == [(1, 0), (1, 1), (2, 0), (2, 1), (4, 0), (4, 1), (5, 0), (5, 1)]
    assert whole.next_scene == 6
    assert whole.views[2].SerializeToString() == read_views(tmp_path, 2)[(2, 0)].SerializeToString()
    monkeypatch.setattr(store_service, "MAX_REPLY_BYTES", 1)  # every scene passes it: one scene a reply
    cut = pbm.StoredViews.FromString(ask("scenes", "2", "9").replies[0])
    assert {v.labels.scene_index for v in cut.views} == {2} and cut.next_scene == 4
    assert ask("scenes", "6", "8").errors == [b"no views of scenes 6..8"]
    assert ask("scenes", "5", "4").errors == [b"scenes 5..4: the last scene is before the first"]
    assert ask("scenes", "5").errors and ask("scenes", "x", "9").errors


def _attach_checkpoint(w: ShardWriter, step: int, data: bytes) -> None:
    """A train result's commit: its provenance and its checkpoint, attached."""
    from factory.store.layout import checkpoint_name

    w.write("/provenance", pbm.Provenance(job_id=f"train-{step}"), step * 10**9)
    w.attach(checkpoint_name(step), "application/x-pytorch", data)
    w.commit()


def test_checkpoint_reads_rescan_only_the_shards_that_changed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """store/read/checkpoint/digest names the newest checkpoint (name, sha256, bytes) without its
    bytes; it and store/read/checkpoint scan no shard while the folder's shards are unchanged,
    and only the changed or new shard once a checkpoint lands."""
    from factory.store import checkpoints
    from factory.store.layout import checkpoint_name

    first, second, third = b"first" * 1000, b"second" * 1000, b"third" * 1000
    w = ShardWriter(tmp_path, metadata={})
    _attach_checkpoint(w, 1, first)
    w.finish()
    reads = StoreReadService(RUN, tmp_path, ["duck"], {})
    scanned: list[str] = []
    real_scan = checkpoints.shard_checkpoint
    monkeypatch.setattr(checkpoints, "shard_checkpoint", lambda path: (scanned.append(path.name), real_scan(path))[1])

    def ask(*parts: str) -> bytes:
        q = Query(keys.store_read(RUN, *parts))
        reads.on_store_read(q)
        assert not q.errors and len(q.replies) == 1, q.errors
        return q.replies[0]

    def digest_of(data: bytes, step: int) -> dict[str, Any]:
        return {"name": checkpoint_name(step), "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}

    assert json.loads(ask("checkpoint", "digest")) == digest_of(first, 1) and scanned == ["shard-00000.mcap"]
    for _ in range(3):
        assert json.loads(ask("checkpoint", "digest")) == digest_of(first, 1)
        assert ask("checkpoint") == first
    assert scanned == ["shard-00000.mcap"]  # unchanged shards: nothing read again
    w = ShardWriter(tmp_path, metadata={})  # a new shard, still open, with a newer checkpoint
    _attach_checkpoint(w, 2, second)
    assert json.loads(ask("checkpoint", "digest")) == digest_of(second, 2) and ask("checkpoint") == second
    assert scanned == ["shard-00000.mcap", "shard-00001.mcap"]
    _attach_checkpoint(w, 3, third)  # the open shard grew: it alone is read again
    assert json.loads(ask("checkpoint", "digest")) == digest_of(third, 3) and ask("checkpoint") == third
    assert scanned == ["shard-00000.mcap", "shard-00001.mcap", "shard-00001.mcap"]
    w.finish()


def test_guard_counts_and_swallows_callback_errors() -> None:
    stats = CoordinatorStats()

    def boom(_: Any) -> None:
        raise ValueError("x")

    Rejections(stats).guard("status", boom)(None)
    assert stats.rejected == {"status_error": 1}


# ---------------------------------------------------------------- the coordinator's wiring
def test_the_coordinator_wires_one_table_and_shares_its_settings(tmp_path: Path) -> None:
    cfg = parse_config(table_config(name="wired"))
    coord = Coordinator(cfg, tmp_path, listen=[], pipeline=NoopPipeline(3), lease_s=5.0, max_payload_bytes=1234)
    try:
        assert coord.claims.table is coord.table is coord.results.table is coord.liveness.table is coord.status_service.table
        assert coord.results.writer is coord.writer is coord.liveness.writer
        assert coord.lease_s == 5.0 and coord.max_payload_bytes == 1234
        coord.lease_s = 60.0
        coord.max_payload_bytes = 1000
        assert (coord.claims.lease_s, coord.liveness.lease_s, coord.results.max_payload_bytes) == (60.0, 60.0, 1000)
        coord.liveness.on_alive(Query(keys.alive("wired", KIND, "w"), kind=zenoh.SampleKind.PUT))
        assert coord.workers == {"w": {KIND}} and coord.unserved_kinds() == []
        assert coord.claims.claim_for("w", KIND).job.lease_s == 60.0
        coord.results.state.halt("the store failed: test")
        assert coord.stopped == "the store failed: test" and coord.status()["stopped"] == coord.stopped
        assert coord.claims.claim_for("w", KIND).reason == "stopped: the store failed: test"
        assert not coord.wait(timeout_s=1)
    finally:
        coord.close()
    with pytest.raises(ConfigError, match="was started with other pipeline settings: "):
        Coordinator(cfg, tmp_path, listen=[], pipeline=NoopPipeline(4))


def test_initial_jobs_are_made_and_queued_in_chunks(tmp_path: Path, monkeypatch: Any) -> None:
    """A run's first jobs are taken from the pipeline as they are queued, a chunk at a time, so
    a million scenes' payloads (each carries the configuration) are never in memory at once."""
    from factory.coordinator import core

    tables: list[Any] = []  # the coordinator's table, once it has queued something
    seen: list[int] = []  # jobs in the table when each job is made
    real_add = core.JobTable.add
    monkeypatch.setattr(core.JobTable, "add", lambda self, jobs: (tables.append(self), real_add(self, jobs))[1])

    class Counting(NoopPipeline):
        def initial_jobs(self):  # type: ignore[no-untyped-def]
            for job in super().initial_jobs():
                seen.append(tables[0].counts()["noop"]["queued"] if tables else 0)
                yield job

    n = 2 * core.ENQUEUE_CHUNK + 5
    coord = Coordinator(parse_config(table_config(name="chunks")), tmp_path, listen=[], pipeline=Counting(n))
    try:
        assert coord.table.counts()["noop"]["queued"] == n
        # the job after each full chunk is made only once that chunk is in the table
        assert seen[core.ENQUEUE_CHUNK - 1] == 0
        assert seen[core.ENQUEUE_CHUNK] == core.ENQUEUE_CHUNK and seen[2 * core.ENQUEUE_CHUNK] == 2 * core.ENQUEUE_CHUNK
    finally:
        coord.close()


def test_a_restart_after_a_durable_but_unrecorded_scene_completes_it(tmp_path: Path) -> None:
    """A crash after a simulate result was fsynced and before the job table said done: the
    restart reads the stored scene back, marks the job done and queues its render job."""
    from factory.backends.physics.settle import settle
    from factory.store.messages import scene_to_proto

    cfg = parse_config(table_config(num_scenes=2))
    first = Coordinator(cfg, tmp_path, listen=[], pipeline=GeneratePipeline(cfg))
    row = first.table.claim("simulate", "w", 30.0)
    assert row is not None
    accepted = first.pipeline.accept(row, scene_to_proto(settle(cfg, row.index), seed=cfg.seed).SerializeToString())
    for topic, msg in accepted.topics:
        first.writer.write(topic, msg, accepted.log_time_ns)
    first.writer.write("/provenance", pbm.Provenance(job_id=row.job_id, kind=row.kind, index=row.index, attempt=row.attempts,
                                                     worker_id="w"), accepted.log_time_ns)
    first.writer.commit()  # durable; the process dies before table.complete (the shard is left unfinished)
    first.table.close()
    again = Coordinator(cfg, tmp_path, listen=[], pipeline=GeneratePipeline(cfg))
    try:
        assert again.table.get(row.job_id).state == DONE
        assert again.table.get("render-000000").state == QUEUED
        assert again.stats.reconciled_jobs == 1
    finally:
        again.writer.finish()
        again.table.close()


# ---------------------------------------------------------------- the reaper and the fleet
class Events:
    def __init__(self) -> None:
        self.sent: list[str] = []

    def put(self, data: str) -> None:
        self.sent.append(data)


def test_the_reaper_logs_counts_and_goes_on_after_an_error(sv: Services) -> None:
    """A status that raises (or a put, or the requeue itself) costs one round, not the reaper:
    a lease that lapses afterwards is still requeued."""
    calls = {"n": 0}

    def flaky_status() -> dict[str, Any]:
        calls["n"] += 1
        if calls["n"] <= 3:
            raise RuntimeError("status failed")
        return sv.status.status()

    stop, events = threading.Event(), Events()
    t = threading.Thread(target=sv.liveness.reap, args=(stop, events, flaky_status, 0.01), daemon=True)
    t.start()
    try:
        deadline = time.time() + 10
        while calls["n"] <= 3 and time.time() < deadline:
            time.sleep(0.01)
        row = sv.table.claim(KIND, "w", 0.05)  # lapses after the errors
        while sv.table.get(row.job_id).state == LEASED and time.time() < deadline:
            time.sleep(0.01)
        assert sv.table.get(row.job_id).state == QUEUED and t.is_alive()
        assert sv.stats.reaper_errors == 3 and events.sent and sv.state.stopped is None
    finally:
        stop.set()
        t.join(5)


def test_a_reaper_that_cannot_go_on_halts_the_coordinator_with_the_reason(sv: Services, monkeypatch: Any) -> None:
    from factory.coordinator.liveness import REAPER_MAX_FAILURES

    def broken(now: float | None = None) -> list[str]:
        raise sqlite3.DatabaseError("database disk image is malformed")

    monkeypatch.setattr(sv.table, "requeue_expired", broken)
    stop = threading.Event()
    t = threading.Thread(target=sv.liveness.reap, args=(stop, Events(), sv.status.status, 0.01), daemon=True)
    t.start()
    try:
        deadline = time.time() + 10
        while sv.state.stopped is None and time.time() < deadline:
            time.sleep(0.01)
        assert sv.state.stopped is not None and "lease reaper" in sv.state.stopped and "malformed" in sv.state.stopped
        assert sv.stats.reaper_errors >= REAPER_MAX_FAILURES and sv.status.status()["stopped"] == sv.state.stopped
        sv.live("w")
        assert sv.claims.claim_for("w", KIND).reason.startswith("stopped: the lease reaper")
    finally:
        stop.set()
        t.join(5)


def test_status_reads_the_fleet_while_liveliness_changes_it(sv: Services) -> None:
    """Tokens come and go on zenoh's threads while status() and claims read the fleet."""
    stop = threading.Event()
    errors: list[BaseException] = []

    def churn() -> None:
        k = 0
        while not stop.is_set():
            for kind in (zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE):
                try:
                    sv.liveness.on_alive(Query(keys.alive(RUN, KIND, f"w{k % 500}"), kind=kind))
                except BaseException as exc:  # noqa: BLE001
                    errors.append(exc)
            k += 1

    threads = [threading.Thread(target=churn, daemon=True) for _ in range(2)]
    for t in threads:
        t.start()
    try:
        for _ in range(2000):
            st = sv.status.status()
            assert isinstance(st["workers"], dict)
            sv.status.unserved_kinds()
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    assert errors == []


def test_close_wakes_every_serving_thread(tmp_path: Path) -> None:
    """Each queryable thread (claims, results, store reads of every served run, assets) is
    woken by a query on its own key: none is left for the join's timeout."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    other = tmp_path / "other-run"
    other.mkdir()
    coord = Coordinator(parse_config(table_config(name="closing")), tmp_path, listen=[f"tcp/127.0.0.1:{port}"],
                        pipeline=NoopPipeline(2), serve_runs={"other-run": other})
    coord.start()
    names = sorted(t.name for t in coord._threads)
    assert names == ["coordinator-claims", "coordinator-reaper", "coordinator-results", "coordinator-store-closing",
                     "coordinator-store-closing-assets", "coordinator-store-other-run"]
    coord.close()
    assert coord.unjoined == [] and not any(t.is_alive() for t in coord._threads)


def test_a_live_worker_id_belongs_to_the_session_that_claims_as_it(sv: Services) -> None:
    sv.live("w")
    assert sv.claims.claim(claim_query("w", claimant=b"a" * 32)).has_job
    taken = sv.claims.claim(claim_query("w", claimant=b"b" * 32))  # someone else naming w
    assert not taken.has_job and "another live session" in taken.reason
    assert sv.stats.rejected == {"claim_foreign_session": 1} and sv.table.counts()[KIND][LEASED] == 1
    # once w's token is gone (its jobs requeued), a new session may claim as w
    sv.liveness.on_alive(Query(keys.alive(RUN, KIND, "w"), kind=zenoh.SampleKind.DELETE))
    sv.live("w")
    assert sv.claims.claim(claim_query("w", claimant=b"b" * 32)).has_job


def test_a_dead_workers_kept_alive_key_delays_its_job_one_lease_at_most(tmp_path: Path) -> None:
    """A peer keeps a dead worker's liveliness key up (no DELETE comes) and renews its lease in
    its name, every way it can without the token: the job is requeued once the lease lapses."""
    sv = Services(tmp_path / "run", lease_s=1.0)
    sv.live("dead")
    job = sv.claims.claim_for("dead", KIND).job
    t0 = time.time()
    for attempt in (0, 1, 2):
        for token in (b"", b"\x00" * 16, job.grant_token[::-1]):
            lease = pbm.Lease(job_id=job.job_id, worker_id="dead", attempt=attempt, grant_token=token)
            sv.liveness.on_lease(Query(keys.lease(RUN, job.job_id), lease.SerializeToString()))
    assert sv.fleet.is_alive("dead", KIND)  # the key stays up
    assert sv.liveness.requeue_lapsed(now=t0 + 0.5) == []
    assert sv.liveness.requeue_lapsed(now=t0 + 1.5) == [job.job_id]
    assert sv.stats.rejected == {"lease_bad_token": 9}
    sv.close()
