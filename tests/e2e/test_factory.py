"""Coordinator + real worker processes over zenoh on loopback, real MCAP files."""

from __future__ import annotations

import json
import re
import signal
import sqlite3
import subprocess
import sys
import time

import pytest
import zenoh
from conftest import ROOT
from factory_helpers import dataset, env, factory, free_endpoint, last_json, spawn_worker, wait_for, write_config
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from factory.coordinator import Coordinator
from factory.pipelines.generate import GeneratePipeline
from factory.queue import keys
from factory.queue.session import make_config, payload_bytes
from factory.scene.load import load_config
from factory.store.layout import is_complete, shards
from factory.store.reader import iter_messages
from schemas import physim_pb2 as pbm

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One undisturbed run with a single worker: the dataset every other run must equal."""
    tmp = tmp_path_factory.mktemp("ref")
    cfg = write_config(tmp)
    factory("up", "--config", str(cfg), "--workers", "1", "--out", str(tmp / "runs"))
    return dataset(tmp / "runs" / "small")


def test_up_with_two_workers_end_to_end(tmp_path, reference):
    cfg = write_config(tmp_path)
    proc = factory("up", "--config", str(cfg), "--workers", "2", "--out", str(tmp_path / "runs"))
    summary = last_json(proc.stdout)
    assert summary["scenes"] == 4 and summary["images"] == 8 and summary["failures"] == 0
    assert re.search(r"factory status --connect\s+tcp/127\.0\.0\.1:\d+", proc.stderr)  # it says where it listens
    folder = tmp_path / "runs" / "small"
    topics_needed = {f"/cam{v}/{c}" for v in range(2) for c in ("rgb", "depth", "mask", "labels", "calibration", "annotations")}
    seen: dict[str, set[int]] = {t: set() for t in topics_needed}
    for path in shards(folder):
        assert is_complete(path)
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, channel, message, decoded in reader.iter_decoded_messages():
                if channel.topic in seen:
                    seen[channel.topic].add(message.log_time // 10**9 - 1)
                if channel.topic.endswith("/depth"):
                    assert decoded.encoding == "16UC1" and len(decoded.data) == 320 * 240 * 2
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert all(s == {0, 1, 2, 3} for s in seen.values()), seen
    assert json.loads(meta["physim.config"]["config_json"])["seed"] == 21
    report = last_json(factory("inspect", str(tmp_path / "runs"), "--json").stdout)
    assert report["scenes_rendered"] == 4 and report["images"] == 8
    plain = factory("inspect", str(tmp_path / "runs"))
    assert "images per class" in plain.stderr and not plain.stdout.strip()  # the table only; JSON with --json
    assert report["channels"]["/cam0/rgb"]["schema"] == "foxglove.CompressedImage"
    assert sum(report["images_per_class"].values()) > 0
    sheet = tmp_path / "sheet.png"
    factory("show", str(folder), "--scene", "1", "--out", str(sheet))
    assert sheet.stat().st_size > 10000
    # two workers produced the same dataset as one
    assert dataset(folder) == reference


def test_three_workers_give_the_same_dataset(tmp_path, reference):
    cfg = write_config(tmp_path)
    factory("up", "--config", str(cfg), "--workers", "3", "--out", str(tmp_path / "runs"))
    got = dataset(tmp_path / "runs" / "small")
    assert got.keys() == reference.keys()
    assert got == reference


def test_kill_9_worker_mid_job_requeues_it(tmp_path, reference):
    cfg = load_config(write_config(tmp_path))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], lease_s=30.0, pipeline=GeneratePipeline(cfg)) as coord:
        victim = spawn_worker(endpoint, "victim")
        leased = wait_for(lambda: [r for r in (coord.table.get(f"{k}-{i:06d}") for k in ("simulate", "render") for i in range(4))
                                   if r is not None and r.state == "leased" and r.worker == "victim"], 60, "a job leased by victim",
                          poll_s=0.002)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        job = leased[0].job_id
        # the liveliness DELETE requeues at once, long before the 30 s lease would lapse
        wait_for(lambda: coord.table.get(job).state != "leased", 10, f"{job} requeued")
        helper = spawn_worker(endpoint, "helper")
        assert coord.wait(timeout_s=120)
        helper.wait(timeout=30)
    assert dataset(tmp_path / "runs" / "small") == reference


def _done_count(db) -> int:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return int(con.execute("SELECT COUNT(*) FROM jobs WHERE state='done'").fetchone()[0])
    except sqlite3.OperationalError:  # created, schema not written yet
        return 0
    finally:
        con.close()


def test_kill_9_coordinator_and_restart(tmp_path, reference):
    cfg = write_config(tmp_path, scenes=4)
    endpoint = free_endpoint()
    args = [sys.executable, "-m", "factory.cli", "coordinator", "--config", str(cfg), "--out", str(tmp_path / "runs"), "--listen", endpoint]
    coord = subprocess.Popen(args, cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
    worker = spawn_worker(endpoint, "w0")
    db = tmp_path / "runs" / "small" / "jobs.sqlite"
    try:
        wait_for(lambda: db.exists() and _done_count(db) >= 3, 120, "three jobs done")
        coord.send_signal(signal.SIGKILL)
        coord.wait()
        time.sleep(0.5)
        coord = subprocess.Popen(args, cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
        out, err = coord.communicate(timeout=180)
        assert coord.returncode == 0, err.decode()[-3000:]
    finally:
        for p in (coord, worker):
            if p is not None and p.poll() is None:
                p.kill()
    folder = tmp_path / "runs" / "small"
    for path in shards(folder):
        assert is_complete(path), f"{path.name} is not a complete MCAP file"
    assert dataset(folder) == reference


def test_malformed_payloads_are_rejected_and_counted(tmp_path):
    cfg = load_config(write_config(tmp_path, scenes=1))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], pipeline=GeneratePipeline(cfg)) as coord, \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        run = coord.run

        def ask(key: str, payload: bytes) -> bytes:
            replies = [r for r in s.get(key, payload=payload, timeout=10.0) if r.ok is not None]
            assert replies, f"no reply on {key}"
            return payload_bytes(replies[0].ok)

        assert not pbm.ClaimReply.FromString(ask(keys.claim(run, "simulate"), b"\xff\xfe garbage")).has_job
        wrong = pbm.Lease(job_id="x", worker_id="y").SerializeToString()  # another message's bytes
        assert not pbm.ClaimReply.FromString(ask(keys.claim(run, "simulate"), wrong)).has_job
        assert not pbm.ClaimReply.FromString(ask(keys.claim(run, "simulate"), b"\x00" * 10_000)).has_job
        ack = pbm.ResultAck.FromString(ask(keys.result(run, "simulate-000000"), b"\x12\x34garbage"))
        assert not ack.accepted
        unknown = pbm.Result(job_id="simulate-999999", worker_id="w").SerializeToString()
        assert pbm.ResultAck.FromString(ask(keys.result(run, "simulate-999999"), unknown)).reason == "unknown job"
        mismatched = pbm.Result(job_id="render-000000", worker_id="w").SerializeToString()
        assert not pbm.ResultAck.FromString(ask(keys.result(run, "simulate-000000"), mismatched)).accepted
        coord.max_payload_bytes = 1000
        assert not pbm.ResultAck.FromString(ask(keys.result(run, "simulate-000000"), b"\x0a" * 5000)).accepted
        coord.max_payload_bytes = 256 * 1024 * 1024
        # a well-formed claim, then an OK result whose payload is garbage: the attempt fails, the job is requeued
        no_token = pbm.ClaimReply.FromString(ask(keys.claim(run, "simulate"),
                                                 pbm.ClaimRequest(worker_id="w", kind="simulate", claimant=b"w" * 32).SerializeToString()))
        assert not no_token.has_job and no_token.reason == "no-liveliness"
        token = s.liveliness().declare_token(keys.alive(run, "simulate", "w"))
        wait_for(lambda: "w" in coord.workers, 5, "liveliness token seen")
        job = pbm.ClaimReply.FromString(ask(keys.claim(run, "simulate"),
                                            pbm.ClaimRequest(worker_id="w", kind="simulate", claimant=b"w" * 32).SerializeToString())).job
        bad = pbm.Result(job_id=job.job_id, worker_id="w", attempt=job.attempt, payload=b"\xff" * 64,
                         grant_token=job.grant_token).SerializeToString()
        assert not pbm.ResultAck.FromString(ask(keys.result(run, job.job_id), bad)).accepted
        assert coord.table.get(job.job_id).state == "queued"
        token.undeclare()
        s.put(keys.lease(run, "simulate-000000"), b"\xff\xff")
        wait_for(lambda: coord.stats.rejected.get("lease_malformed"), 5, "malformed lease counted")
        s.put(keys.lease(run, "simulate-000000"), b"\x0a" * 100_000)  # bounded before it is copied or parsed
        wait_for(lambda: coord.stats.rejected.get("lease_oversized"), 5, "oversized lease counted")
        assert coord.stats.rejected["lease_malformed"] == 1
        rejected = coord.stats.rejected
        assert rejected["claim_malformed"] == 2 and rejected["claim_oversized"] == 1
        assert rejected["result_malformed"] == 3 and rejected["result_unknown_job"] == 1 and rejected["result_oversized"] == 1
        # and it keeps serving real workers
        worker = spawn_worker(endpoint, "real")
        assert coord.wait(timeout_s=120)
        worker.wait(timeout=30)
        assert coord.status()["counts"]["render"]["done"] == 1


def test_failing_handler_is_retried_then_failed_and_reported(tmp_path):
    cfg = load_config(write_config(tmp_path, scenes=2))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], max_attempts=3, backoff_base_s=0.2, pipeline=GeneratePipeline(cfg)) as coord:
        worker = spawn_worker(endpoint, "flaky", "--handler", "simulate=e2e_handlers:always_fails")
        t0 = time.time()
        assert coord.wait(timeout_s=60)
        elapsed = time.time() - t0
        status = json.loads(factory("status", "--connect", endpoint, "--json").stdout.splitlines()[-1])[0]
        worker.wait(timeout=30)
    assert elapsed >= 0.2 + 0.4  # two backoffs between three attempts
    assert status["counts"]["simulate"]["failed"] == 2
    assert {f["job_id"] for f in status["failures"]} == {"simulate-000000", "simulate-000001"}
    assert all(f["attempts"] == 3 and "deliberate failure" in f["error"] for f in status["failures"])
    report = last_json(factory("inspect", str(tmp_path / "runs" / "small"), "--json").stdout)
    assert len(report["failed_jobs"]) == 2 and "deliberate failure" in report["failed_jobs"][0]["error"]
    assert "render" not in report["jobs"]


def test_bad_config_fails_before_any_job(tmp_path):
    cfg = write_config(tmp_path)
    cfg.write_text(cfg.read_text().replace('builtin = "mug"', 'path = "missing_mesh.obj"'))
    proc = factory("up", "--config", str(cfg), "--workers", "1", "--out", str(tmp_path / "runs"), check=False)
    assert proc.returncode == 2
    assert "missing_mesh.obj" in proc.stderr and "objects[1].path" in proc.stderr
    assert not (tmp_path / "runs").exists()


def test_scale_downs_release_unstarted_jobs_without_spending_attempts(tmp_path):
    """A worker stopped with SIGTERM gives back the batch jobs it holds but never started: they
    are queued again without counting an attempt, so with one attempt per job, three scale-downs
    in a row fail nothing and the run completes."""
    from factory.pipelines.generate import NoopPipeline

    cfg = load_config(write_config(tmp_path, scenes=1))
    endpoint = free_endpoint()
    n = 4000
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], max_attempts=1, pipeline=NoopPipeline(n)) as coord:
        for k in range(3):
            w = spawn_worker(endpoint, f"scaled-{k}", "--kinds", "noop", "--handler", "noop=e2e_handlers:blinks")
            before = coord.table.counts()["noop"]["done"]
            wait_for(lambda: coord.table.counts()["noop"]["done"] >= before + 100, 60, "a hundred jobs done")  # noqa: B023
            w.send_signal(signal.SIGTERM)
            assert w.wait(timeout=30) == 0
            c = coord.table.counts()["noop"]
            assert c["failed"] == 0 and c["leased"] == 0 and c["done"] < n, c  # released, not failed, none left leased
        assert coord.stats.released > 0  # (a batch of 2 ms jobs is held at every moment of the run)
        last = spawn_worker(endpoint, "last", "--kinds", "noop", "--handler", "noop=e2e_handlers:blinks")
        assert coord.wait(timeout_s=120)
        last.wait(timeout=30)
        assert coord.table.counts()["noop"] == {"queued": 0, "leased": 0, "done": n, "failed": 0}
        assert "result_not_holder" not in coord.stats.rejected and "result_bad_token" not in coord.stats.rejected


def test_sigterm_lets_a_worker_finish_cleanly(tmp_path):
    cfg = load_config(write_config(tmp_path, scenes=2))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], pipeline=GeneratePipeline(cfg)) as coord:
        w = spawn_worker(endpoint, "term")
        wait_for(lambda: coord.table.counts().get("simulate", {}).get("done", 0) >= 1, 60, "a job done")
        w.send_signal(signal.SIGTERM)
        assert w.wait(timeout=30) == 0
        rows = [coord.table.get(f"{k}-{i:06d}") for k in ("simulate", "render") for i in range(2)]
        assert not any(r is not None and r.state == "leased" for r in rows)
        done = {r.job_id for r in rows if r is not None and r.state == "done"}

    stored = {m.message.job_id for m in iter_messages(tmp_path / "runs" / "small", {"/provenance"})}
    assert done and done == stored  # the job it was doing at SIGTERM was finished and stored, nothing half-done


def test_train_job_through_the_factory(tmp_path):
    """`factory up --train-steps`: after the last render a train job reads the run through the
    store API; its checkpoint becomes an MCAP attachment that `factory evaluate` loads."""
    cfg = write_config(tmp_path, scenes=2)
    out = tmp_path / "runs"
    summary = last_json(factory("up", "--config", str(cfg), "--workers", "1", "--out", str(out), "--train-steps", "3").stdout)
    assert summary["failures"] == 0
    report = last_json(factory("inspect", str(out / "small"), "--json").stdout)
    assert report["jobs"]["train"] == {"done": 1}
    assert report["channels"]["/train/metrics"]["messages"] >= 1
    ev = last_json(factory("evaluate", "--model", str(out / "small"), "--on", str(out / "small"),
                           "--out", str(tmp_path / "eval"), "--score-threshold", "0.01").stdout)
    assert ev["images"] == 4 and 0.0 <= ev["success_rate"] <= 1.0
    assert (tmp_path / "eval" / "detections.png").is_file()


def test_a_job_failed_by_a_lost_worker_is_recorded_and_inspected(tmp_path):
    cfg = load_config(write_config(tmp_path, scenes=1))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], max_attempts=1, lease_s=30.0, pipeline=GeneratePipeline(cfg)) as coord:
        victim = spawn_worker(endpoint, "victim", "--handler", "simulate=e2e_handlers:sleeps")
        wait_for(lambda: coord.table.get("simulate-000000").state == "leased", 60, "the job leased", poll_s=0.01)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        assert coord.wait(timeout_s=20)  # its last attempt: failed at once, not after the lease
    recorded = [m.message for m in iter_messages(tmp_path / "runs" / "small", {"/failures"})]
    assert [(f.job_id, f.attempts) for f in recorded] == [("simulate-000000", 1)] and "victim disappeared" in recorded[0].error
    report = last_json(factory("inspect", str(tmp_path / "runs" / "small"), "--json").stdout)
    assert [f["job_id"] for f in report["failed_jobs"]] == ["simulate-000000"]
    assert "victim disappeared" in report["failed_jobs"][0]["error"]


def test_factory_cancel_ends_a_run_and_a_restart_keeps_it_cancelled(tmp_path, monkeypatch):
    cfg_path = write_config(tmp_path, scenes=3)
    release = tmp_path / "release"  # the worker's job is held until the run is cancelled
    monkeypatch.setenv("PHYSIM_TEST_RELEASE", str(release))
    ep = free_endpoint()
    args = [sys.executable, "-m", "factory.cli", "coordinator", "--config", str(cfg_path), "--out", str(tmp_path / "runs"), "--listen", ep]
    coord = subprocess.Popen(args, cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    worker = None
    try:
        wait_for(lambda: coord.poll() is not None or factory("status", "--connect", ep, "--run", "small", check=False).returncode == 0,
                 60, "the coordinator answering")
        worker = spawn_worker(ep, "slow", "--handler", "simulate=e2e_handlers:naps", "--exit-when-done")
        db = tmp_path / "runs" / "small" / "jobs.sqlite"
        wait_for(lambda: _states(db).get("leased", 0) == 1, 60, "a job leased", poll_s=0.05)
        done = factory("cancel", "--connect", ep, "--run", "small", "--reason", "wrong table size")
        (answer,) = last_json(done.stdout)
        assert answer["cancelled"] == 3 and "wrong table size" in answer["reason"]  # the 3 simulate jobs (renders follow them)
        release.touch()
        out, err = coord.communicate(timeout=60)  # the run is over: the coordinator ends, failing
        assert worker.wait(timeout=60) == 0  # told the run is done; its late result refused
    finally:
        for p in (coord, worker):
            if p is not None and p.poll() is None:
                p.kill()
    assert coord.returncode == 1 and "wrong table size" in out + err
    assert last_json(out)["failures"] == 3 and "wrong table size" in last_json(out)["cancelled"]
    report = last_json(factory("inspect", str(tmp_path / "runs" / "small"), "--json").stdout)
    assert len(report["failed_jobs"]) == 3 and all("wrong table size" in f["error"] for f in report["failed_jobs"])
    # started again on the same folder: still cancelled, nothing queued again
    again = factory("coordinator", "--config", str(cfg_path), "--out", str(tmp_path / "runs"), "--listen", free_endpoint(),
                    check=False, timeout=60)
    assert again.returncode == 1 and last_json(again.stdout)["failures"] == 3 and _states(db) == {"failed": 3}
    nobody = factory("cancel", "--connect", free_endpoint(), "--run", "small", check=False, timeout=60)
    assert nobody.returncode == 2 and "cannot reach a coordinator" in " ".join(nobody.stderr.split() + nobody.stdout.split())


def test_one_fleet_serves_two_runs_at_once(tmp_path):
    """A second run's coordinator joins the first one's router as a peer; workers of `--run *`
    claim from both (each claim is answered by both runs), ship each run's results to it, and
    end only when both runs are done. Each run's dataset equals the run made alone."""
    a = load_config(write_config(tmp_path, name="a", scenes=2))
    b = load_config(write_config(tmp_path, name="b", scenes=3, seed=22))
    ep = free_endpoint()
    with Coordinator(a, tmp_path / "fleet", listen=[ep], pipeline=GeneratePipeline(a)) as ca, \
            Coordinator(b, tmp_path / "fleet", listen=[], mode="peer", connect=[ep], pipeline=GeneratePipeline(b)) as cb:
        worker = subprocess.run([sys.executable, "-m", "factory.cli", "worker", "--connect", ep, "--exit-when-done", "--id", "w"],
                                cwd=ROOT, env=env(), stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
        assert worker.returncode == 0, worker.stderr[-3000:]
        assert ca.is_done() and cb.is_done(), (ca.status()["counts"], cb.status()["counts"])
        assert (ca.status()["images"], cb.status()["images"]) == (4, 6)
        assert ca.status()["rejected"] == {} and cb.status()["rejected"] == {}
    ep2 = free_endpoint()
    with Coordinator(b, tmp_path / "alone-runs", listen=[ep2], pipeline=GeneratePipeline(b)) as c:
        w = spawn_worker(ep2, "w2", "--exit-when-done")
        assert c.wait(timeout_s=300)
        w.wait(timeout=60)
    assert dataset(tmp_path / "fleet" / "b") == dataset(tmp_path / "alone-runs" / "b")


def _states(db) -> dict:  # type: ignore[no-untyped-def]
    import sqlite3

    con = sqlite3.connect(str(db))
    try:
        return dict(con.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state").fetchall())
    except sqlite3.OperationalError:
        return {}
    finally:
        con.close()


def test_a_run_continues_from_its_folder_alone(tmp_path):
    from dataclasses import asdict

    from factory.backends.detector.engine import TrainConfig
    from factory.pipelines.generate import GeneratePipeline
    from factory.store.reader import latest_checkpoint_bytes

    cfg_path = write_config(tmp_path, scenes=2)
    cfg = load_config(cfg_path)
    train_json = json.dumps(asdict(TrainConfig(steps=2, batch=2, min_size=240, max_size=320, checkpoint_every=2)))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], pipeline=GeneratePipeline(cfg, train_json)) as coord:
        assert coord.status()["unserved_kinds"] == ["simulate"]  # queued, and nobody to do it
        shown = factory("status", "--connect", endpoint)
        assert "no live worker serves simulate" in " ".join(shown.stderr.split())
    folder = tmp_path / "runs" / "small"
    # started with a train stage: a restart that forgets --train-steps is refused and told how to continue
    bad = factory("coordinator", "--config", str(cfg_path), "--out", str(tmp_path / "runs"), "--listen", free_endpoint(), check=False)
    assert bad.returncode == 2 and "--resume" in bad.stderr
    ep = free_endpoint()
    resumed = subprocess.Popen([sys.executable, "-m", "factory.cli", "coordinator", "--resume", str(folder), "--listen", ep],
                               cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    worker = spawn_worker(ep, "w", "--kinds", "simulate,render,train")
    try:
        out, err = resumed.communicate(timeout=300)
    finally:
        worker.kill()
    assert resumed.returncode == 0, err[-3000:]
    assert last_json(out)["scenes"] == 2
    found = latest_checkpoint_bytes(folder)
    assert found is not None and found[0] == "checkpoint-0000002.pt"


def _ask(session, key: str, msg) -> bytes:  # type: ignore[no-untyped-def]
    """One query of the coordinator, as a peer would send it; the first reply's bytes."""
    replies = [r for r in session.get(key, payload=msg.SerializeToString(), timeout=10.0) if r.ok is not None]
    assert replies, f"no reply on {key}"
    return payload_bytes(replies[0].ok)


def test_results_only_from_the_lease_holder(tmp_path):
    """A forged OK result and a stale error are refused and counted; a late OK result of a lapsed
    lease is the first completed one; the holder's own failure still counts."""
    cfg = load_config(write_config(tmp_path, scenes=2))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], lease_s=0.5, pipeline=GeneratePipeline(cfg)) as coord, \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        run = coord.run

        def ask(key: str, msg) -> bytes:  # type: ignore[no-untyped-def]
            return _ask(s, key, msg)

        grants: dict[tuple[str, int], bytes] = {}  # (job, attempt) -> the token its claim reply carried

        def claim(worker: str) -> pbm.Job:
            reply = pbm.ClaimReply.FromString(ask(keys.claim(run, "simulate"), pbm.ClaimRequest(worker_id=worker, kind="simulate",
                                                                                              claimant=worker.encode() * 16)))
            assert reply.has_job, reply.reason
            grants[(reply.job.job_id, reply.job.attempt)] = reply.job.grant_token
            return reply.job

        def result(job_id: str, worker: str, attempt: int, status=pbm.Result.OK, payload: bytes = b"") -> pbm.ResultAck:  # type: ignore[no-untyped-def]
            return pbm.ResultAck.FromString(ask(keys.result(run, job_id), pbm.Result(
                job_id=job_id, worker_id=worker, attempt=attempt, status=status, error="boom", payload=payload,
                grant_token=grants.get((job_id, attempt), b""))))

        tokens = [s.liveliness().declare_token(keys.alive(run, "simulate", w)) for w in ("a", "b")]
        wait_for(lambda: {"a", "b"} <= set(coord.workers), 5, "liveliness tokens seen")
        job = claim("a")
        # a peer that never held the lease: its OK result is not stored
        forged = result(job.job_id, "mallory", job.attempt, payload=b"\xff")
        assert not forged.accepted and coord.table.get(job.job_id).state == "leased"
        # a lapse (no renewals): b gets attempt 2; a's late FATAL must not fail it under b
        wait_for(lambda: coord.table.get(job.job_id).state == "queued", 10, "the lease lapsed")
        coord.lease_s = 60.0  # b's lease must not lapse too while the test speaks for a
        again = claim("b")
        assert again.job_id == job.job_id and again.attempt == 2
        assert not result(job.job_id, "a", 1, pbm.Result.FATAL).accepted
        assert coord.table.get(job.job_id).state == "leased" and coord.table.get(job.job_id).worker == "b"
        assert coord.stats.rejected["result_bad_token"] == 1 and coord.stats.rejected["result_not_holder"] == 1
        # the holder's own error counts: attempt 2 is requeued with backoff
        assert result(job.job_id, "b", 2, pbm.Result.ERROR).accepted
        assert coord.table.get(job.job_id).state == "queued"
        # a's late OK result of its lapsed attempt 1 is the first completed one: stored, the job done
        from factory.backends.physics.settle import settle
        from factory.store.messages import scene_to_proto

        settled = scene_to_proto(settle(cfg, 0), seed=cfg.seed).SerializeToString()  # what a's attempt computed
        late = result(job.job_id, "a", 1, payload=settled)
        assert late.accepted and coord.table.get(job.job_id).state == "done"
        # a partition's case: a's lease lapses, the requeued job is done by b, then a's late OK
        # result of the same scene arrives: deduplicated, never stored twice (checked below)
        coord.lease_s = 0.5
        other = claim("a")
        wait_for(lambda: coord.table.get(other.job_id).state == "queued", 10, "the second lease lapsed")
        coord.lease_s = 60.0
        again = claim("b")
        assert again.job_id == other.job_id and again.attempt == 2
        settled1 = scene_to_proto(settle(cfg, other.index), seed=cfg.seed).SerializeToString()
        assert result(other.job_id, "b", 2, payload=settled1).accepted
        assert coord.table.get(other.job_id).state == "done" and coord.table.get(other.job_id).worker == "b"
        dup = result(other.job_id, "a", 1, payload=settled1)
        assert dup.accepted and dup.duplicate
        for t in tokens:
            t.undeclare()
        worker = spawn_worker(endpoint, "real")
        assert coord.wait(timeout_s=120)
        worker.wait(timeout=30)
        report = coord.status()
    assert report["counts"]["render"]["done"] == 2 and not report["failures"], report["counts"]
    states = dataset(tmp_path / "runs" / cfg.name)["states"]  # raises on any scene or view stored twice
    assert sorted(states) == [0, 1]


def test_a_full_disk_stops_the_coordinator_with_a_clear_error(tmp_path):
    """The store's filesystem fills up mid-run: the coordinator stops handing out jobs and
    acknowledging results and says why; nothing hangs, nothing unacknowledged is marked done."""
    disk = tmp_path / "disk"
    disk.mkdir()
    # 720 KiB: the job table's write-ahead log, the store index's and the first results
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=720k", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("mounting a small tmpfs needs root")
    try:
        cfg = load_config(write_config(tmp_path, scenes=12))
        endpoint = free_endpoint()
        with Coordinator(cfg, disk, listen=[endpoint], pipeline=GeneratePipeline(cfg)) as coord:
            worker = spawn_worker(endpoint, "w")
            try:
                wait_for(lambda: coord.stopped, 120, "the coordinator to stop")
                assert not coord.wait(timeout_s=1)
                st = coord.status()
                assert ("No space left on device" in st["stopped"] or "disk is full" in st["stopped"]) and not st["done"]
                reply = coord.claims.claim_for("w", "render")
                assert not reply.has_job and reply.reason.startswith("stopped: ")
            finally:
                worker.kill()
                worker.wait()
            done_renders = coord.table.counts().get("render", {}).get("done", 0)
        assert done_renders < 12
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_a_spoofed_liveliness_token_releases_nothing(tmp_path):
    """A peer that declares and drops tokens under a live worker's id (its own kind, or another)
    requeues none of its jobs; the worker's own death still does, at once."""
    cfg = load_config(write_config(tmp_path, scenes=1))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], lease_s=30.0, pipeline=GeneratePipeline(cfg)) as coord, \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        victim = spawn_worker(endpoint, "victim", "--handler", "simulate=e2e_handlers:sleeps")
        wait_for(lambda: coord.table.get("simulate-000000").state == "leased", 60, "the job leased", poll_s=0.01)
        for kind in ("render", "simulate"):
            token = s.liveliness().declare_token(keys.alive(coord.run, kind, "victim"))
            time.sleep(0.3)
            token.undeclare()
        time.sleep(1.0)
        row = coord.table.get("simulate-000000")
        assert row.state == "leased" and row.worker == "victim" and row.attempts == 1
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        wait_for(lambda: coord.table.get("simulate-000000").state == "queued", 10, "requeued when the worker really died")


def test_kill_9_coordinator_at_640x480_on_lmo_where_every_result_crosses_a_chunk(shared_data, tmp_path):
    """Render results of several MiB (four 640x480 views each), the coordinator killed mid-run:
    after the restart the dataset equals the undisturbed one, every view and job stored once."""
    cfg = str(ROOT / "examples" / "lmo.toml")
    factory("up", "--config", cfg, "--scenes", "3", "--workers", "1", "--out", str(tmp_path / "ref"), timeout=300)
    reference = dataset(tmp_path / "ref" / "lmo")
    per_scene = sum(len(m.data) for m in iter_messages(tmp_path / "ref" / "lmo", decode=False) if m.log_time_ns == 10**9)
    assert per_scene > 4 * 1024 * 1024  # one render result is more than the old 4 MiB chunk
    endpoint = free_endpoint()
    args = [sys.executable, "-m", "factory.cli", "coordinator", "--config", cfg, "--scenes", "3", "--out", str(tmp_path / "runs"),
            "--listen", endpoint]
    coord = subprocess.Popen(args, cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
    worker = spawn_worker(endpoint, "w0")
    db = tmp_path / "runs" / "lmo" / "jobs.sqlite"
    try:
        wait_for(lambda: db.exists() and _done_count(db) >= 4, 180, "a render result stored")
        coord.send_signal(signal.SIGKILL)
        coord.wait()
        coord = subprocess.Popen(args, cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
        out, err = coord.communicate(timeout=300)
        assert coord.returncode == 0, err.decode()[-3000:]
    finally:
        for p in (coord, worker):
            if p is not None and p.poll() is None:
                p.kill()
    folder = tmp_path / "runs" / "lmo"
    assert all(is_complete(p) for p in shards(folder))
    assert dataset(folder) == reference


def test_a_claim_whose_reply_was_lost_is_handed_again(tmp_path):
    """A worker claims only when it holds no job of the kind, so jobs still leased to it when it
    claims were granted in a reply it never got (answered after it stopped waiting, or lost):
    they are handed again, same attempt, instead of lapsing unworked and costing an attempt."""
    from factory.backends.physics.settle import settle
    from factory.store.messages import scene_to_proto

    cfg = load_config(write_config(tmp_path, scenes=4))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], lease_s=30.0, pipeline=GeneratePipeline(cfg)) as coord, \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        run = coord.run
        tokens = [s.liveliness().declare_token(keys.alive(run, "simulate", w)) for w in ("a", "b")]
        wait_for(lambda: {"a", "b"} <= set(coord.workers), 5, "liveliness tokens seen")

        def claim(worker: str, n: int) -> list:  # type: ignore[type-arg]
            reply = pbm.ClaimReply.FromString(_ask(s, keys.claim(run, "simulate"),
                                                   pbm.ClaimRequest(worker_id=worker, kind="simulate", max_jobs=n,
                                                                    claimant=worker.encode() * 16)))
            return [reply.job, *reply.more] if reply.has_job else []

        lost = claim("a", 2)  # its reply "never arrived"
        assert [j.index for j in lost] == [0, 1]
        again = claim("a", 1)
        assert [(j.job_id, j.attempt) for j in again] == [(lost[0].job_id, lost[0].attempt)]
        latest = claim("a", 4)
        assert [(j.job_id, j.attempt) for j in latest] == [(j.job_id, j.attempt) for j in lost]
        assert all(a.grant_token != b.grant_token for a, b in zip(latest, lost))
        lost = latest  # handed again with new tokens: the lost replies' are void
        assert [j.index for j in claim("b", 1)] == [2]  # another worker gets fresh jobs
        # a result's ack that asks for more hands the still-leased one first
        res = pbm.Result(job_id=lost[0].job_id, worker_id="a", attempt=lost[0].attempt, next_kind="simulate", next_max_jobs=1,
                         grant_token=lost[0].grant_token,
                         payload=scene_to_proto(settle(cfg, 0), seed=cfg.seed).SerializeToString())
        ack = pbm.ResultAck.FromString(_ask(s, keys.result(run, lost[0].job_id), res))
        assert ack.accepted and ack.next.has_job and ack.next.job.job_id == lost[1].job_id
        assert ack.next.job.attempt == lost[1].attempt == 1
        assert coord.table.get(lost[1].job_id).attempts == 1
        for t in tokens:
            t.undeclare()


def test_batched_claims_and_results(tmp_path):
    """A claim of several jobs gets them in index order, all leased to the asker; a ResultBatch
    is checked result by result (a forged one inside is refused and counted, the others are
    stored), and its ack carries the next jobs."""
    from factory.backends.physics.settle import settle
    from factory.store.messages import scene_to_proto

    cfg = load_config(write_config(tmp_path, scenes=5))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], lease_s=30.0, pipeline=GeneratePipeline(cfg)) as coord, \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        run = coord.run

        def ask(key: str, msg) -> bytes:  # type: ignore[no-untyped-def]
            return _ask(s, key, msg)

        token = s.liveliness().declare_token(keys.alive(run, "simulate", "a"))
        wait_for(lambda: "a" in coord.workers, 5, "liveliness token seen")
        reply = pbm.ClaimReply.FromString(ask(keys.claim(run, "simulate"), pbm.ClaimRequest(worker_id="a", kind="simulate", max_jobs=3,
                                                                                          claimant=b"a" * 32)))
        jobs = [reply.job, *reply.more]
        assert [j.index for j in jobs] == [0, 1, 2]
        assert all(coord.table.get(j.job_id).state == "leased" and coord.table.get(j.job_id).worker == "a" for j in jobs)
        results = [pbm.Result(job_id=j.job_id, worker_id="a", attempt=j.attempt, grant_token=j.grant_token,
                              payload=scene_to_proto(settle(cfg, j.index), seed=cfg.seed).SerializeToString()) for j in jobs[:2]]
        results.append(pbm.Result(job_id=jobs[2].job_id, worker_id="a", attempt=jobs[2].attempt, payload=b"\xff"))  # no token
        results[-1].next_kind, results[-1].next_max_jobs = "simulate", 4
        back = pbm.ResultBatchAck.FromString(ask(keys.result(run, keys.RESULT_BATCH), pbm.ResultBatch(results=results)))
        assert [a.accepted for a in back.acks] == [True, True, False]
        assert coord.stats.rejected["result_bad_token"] == 1
        assert [coord.table.get(j.job_id).state for j in jobs] == ["done", "done", "leased"]
        # the forged last result was refused, so no next jobs ride on its ack
        assert not back.next.has_job
        # a malformed batch is refused as a whole and counted
        bad = pbm.ResultBatchAck.FromString(ask(keys.result(run, keys.RESULT_BATCH), pbm.Job(job_id="x")))
        assert not bad.acks and coord.stats.rejected["result_malformed"] >= 1
        token.undeclare()
        worker = spawn_worker(endpoint, "real")
        assert coord.wait(timeout_s=120)
        worker.wait(timeout=30)
        report = coord.status()
    assert report["counts"]["simulate"]["done"] == 5 and report["counts"]["render"]["done"] == 5 and not report["failures"]
