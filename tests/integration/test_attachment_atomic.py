"""A result with attachments (a train job's checkpoint) is stored wholly or not at all: after a
crash between the checkpoint's bytes and the chunk holding its result's `/provenance`, the
orphan checkpoint is seen by no reader, served by no `store/read/checkpoint`, and dropped by
recovery; the job runs again and the run holds exactly one checkpoint. Real coordinators, a
real worker, real MCAP files; the crash is the shard cut where the result's chunk starts."""

from __future__ import annotations

import json
import sqlite3
import sys
import threading
from pathlib import Path
from typing import Any

import zenoh
from conftest import table_config
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
from factory_helpers import free_endpoint, wait_for  # noqa: E402

from factory.coordinator import Coordinator  # noqa: E402
from factory.pipelines.generate import train_accepted  # noqa: E402
from factory.queue import keys  # noqa: E402
from factory.queue.jobs import TRAIN, JobRow, JobTable, NewJob, job_id  # noqa: E402
from factory.queue.session import make_config, payload_bytes  # noqa: E402
from factory.queue.worker import Worker  # noqa: E402
from factory.scene.load import parse_config  # noqa: E402
from factory.store.layout import after_scenes_ns, checkpoint_name, shards  # noqa: E402
from factory.store.mcap_records import records  # noqa: E402
from factory.store.reader import iter_messages, latest_checkpoint_bytes  # noqa: E402
from factory.store.writer import ShardWriter  # noqa: E402
from schemas import physim_pb2 as pbm  # noqa: E402

JOB = job_id(TRAIN, 0)
NAME = checkpoint_name(2)
CHECKPOINT = b"PK\x03\x04" + bytes(range(256)) * 512  # 128 KiB: a checkpoint's bytes, as the store sees them
GATE = threading.Event()  # the train handler returns once the test has seen its job leased


def handle(job: pbm.Job, ctx: dict[str, Any]) -> bytes:
    """The worker's train handler here: the checkpoint above, after the gate opens."""
    assert GATE.wait(60), "the test never opened the gate"
    res = pbm.TrainResult(checkpoint=CHECKPOINT, summary_json=json.dumps({"steps": 2}))
    res.metrics.add(step=2, loss=0.5)
    return res.SerializeToString()


class OneTrainJob:
    """A run of one train job whose result stores what a real one does (its metrics, its
    checkpoint as an attachment: `train_accepted`), without torch."""

    kinds = (TRAIN,)
    generator = "train-test"
    source = "synthetic"
    config_json = json.dumps({"train-test": 1})
    asset_files: dict[str, Path] = {}

    def __init__(self) -> None:
        self.cfg = parse_config(table_config(name="atomic", num_scenes=1))

    def initial_jobs(self) -> list[NewJob]:
        return [NewJob(JOB, TRAIN, 0, 7, b"")]

    def stage_jobs(self, table: JobTable) -> list[NewJob]:
        return []

    def accept(self, row: JobRow, payload: bytes) -> Any:
        return train_accepted(pbm.TrainResult.FromString(payload), after_scenes_ns(1), 2)

    def restart_spec(self) -> dict[str, Any]:
        return {"pipeline": "train-test"}

    def scene_followups(self, scene: pbm.SceneState) -> list[NewJob]:
        return []

    def total(self, kind: str) -> int:
        return 1


def _attachments(folder: Path) -> list[str]:
    """The attachment records in the shards, as any MCAP reader finds them."""
    names: list[str] = []
    for path in shards(folder):
        with open(path, "rb") as f:
            try:
                for a in NonSeekingReader(f, record_size_limit=None).iter_attachments():
                    names.append(a.name)
            except Exception:  # noqa: BLE001 - a truncated tail ends the file for every reader
                pass
    return names


def _served_checkpoint(endpoint: str, run: str) -> tuple[bool, bytes]:
    """store/read/checkpoint as a remote reader asks it: (ok, the reply's bytes)."""
    with zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        replies = list(s.get(keys.store_read(run, "checkpoint"), timeout=10.0))
    assert len(replies) == 1, replies
    r = replies[0]
    return (r.ok is not None, payload_bytes(r.ok if r.ok is not None else r.err))


def _run_job(coord: Coordinator, endpoint: str, on_leased: Any = None) -> None:
    """A worker does the run's train job; `on_leased` runs while the job is leased."""
    GATE.clear()
    worker = Worker([endpoint], [TRAIN], run=coord.run, worker_id="trainer", exit_when_done=True,
                    handlers={TRAIN: f"{__name__}:handle"})
    thread = threading.Thread(target=worker.serve, daemon=True)
    thread.start()
    try:
        wait_for(lambda: coord.table.get(JOB).state == "leased", 60, "the train job leased", poll_s=0.01)
        if on_leased is not None:
            on_leased()
        GATE.set()
        assert coord.wait(timeout_s=60), coord.status()
    finally:
        GATE.set()
        worker.stop.set()
        thread.join(timeout=30)


def test_a_checkpoint_whose_result_was_lost_is_never_seen_and_the_rerun_leaves_one(tmp_path: Path) -> None:
    first = tmp_path / "first"
    crashed = tmp_path / "crashed" / "atomic"
    crashed.mkdir(parents=True)
    endpoint = free_endpoint()

    def snapshot_table() -> None:  # the job table as a crash during the result's commit leaves it
        with sqlite3.connect(first / "atomic" / "jobs.sqlite") as src, sqlite3.connect(crashed / "jobs.sqlite") as dst:
            src.backup(dst)

    with Coordinator(OneTrainJob().cfg, first, listen=[endpoint], pipeline=OneTrainJob(), lease_s=30.0) as coord:
        _run_job(coord, endpoint, snapshot_table)
    (shard,) = shards(first / "atomic")
    data = shard.read_bytes()
    with open(shard, "rb") as f:
        found = list(records(f, 0, None))
    attachment = next(pos for pos, op, _ in found if op == Opcode.ATTACHMENT)
    chunk = next(pos for pos, op, _ in found if op == Opcode.CHUNK and pos > attachment)
    # the crash: the checkpoint's bytes reached the file, the chunk of its result (metrics,
    # /provenance) did not
    (crashed / shard.name).write_bytes(data[:chunk])
    assert _attachments(crashed) == [NAME]  # the orphan is in the file
    assert latest_checkpoint_bytes(crashed) is None  # and no reader sees it, even before recovery

    endpoint = free_endpoint()
    with Coordinator(OneTrainJob().cfg, crashed.parent, listen=[endpoint], pipeline=OneTrainJob(), lease_s=30.0) as coord:
        assert coord.table.get(JOB).state == "queued"  # no /provenance: the job was never done
        assert _attachments(crashed) == []  # recovery dropped the orphan
        assert latest_checkpoint_bytes(crashed) is None
        assert _served_checkpoint(endpoint, coord.run) == (False, b"run atomic holds no checkpoint")
        _run_job(coord, endpoint)
        assert _served_checkpoint(endpoint, coord.run) == (True, CHECKPOINT)
    assert _attachments(crashed) == [NAME]  # exactly one checkpoint-N.pt
    assert latest_checkpoint_bytes(crashed) == (NAME, CHECKPOINT)
    assert [m.message.job_id for m in iter_messages(crashed, {"/provenance"})] == [JOB]


def test_nothing_of_an_uncommitted_attachment_is_in_the_file(tmp_path: Path) -> None:
    """kill -9 before commit(): the shard holds no attachment (mcap would write it straight to
    the file, outside the chunk that is only written at commit)."""
    w = ShardWriter(tmp_path, metadata={"physim.run": {"run": "t"}})
    w.write("/provenance", pbm.Provenance(job_id="j0"), 10**9)
    w.commit()
    w.write("/train/metrics", pbm.TrainMetrics(step=2), 2 * 10**9)
    w.attach(NAME, "application/x-pytorch", CHECKPOINT)
    w.write("/provenance", pbm.Provenance(job_id="j1"), 2 * 10**9)
    w._file.flush()  # whatever the process had written reached the file
    (path,) = shards(tmp_path)
    crashed = path.read_bytes()
    w.commit()
    w.finish()
    assert latest_checkpoint_bytes(tmp_path) == (NAME, CHECKPOINT)  # committed: there
    path.write_bytes(crashed)
    assert _attachments(tmp_path) == [] and latest_checkpoint_bytes(tmp_path) is None
    assert [m.message.job_id for m in iter_messages(tmp_path, {"/provenance"})] == ["j0"]
