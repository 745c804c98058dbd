import io
from pathlib import Path

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from factory.store.layout import is_complete, shards
from factory.store.reader import iter_messages, read_metadata, recover_shard
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm


def _write(folder: Path, n: int, **kw) -> ShardWriter:
    w = ShardWriter(folder, metadata={"physim.run": {"run": "t"}}, **kw)
    for i in range(n):
        w.write("/provenance", pbm.Provenance(job_id=f"j{i}", index=i), (i + 1) * 10**9)
        w.write("/cam0/rgb", CompressedImage(format="png", data=bytes(1000)), (i + 1) * 10**9)
        w.commit()
    return w


def test_round_trip_with_official_decoders(tmp_path):
    _write(tmp_path, 5).finish()
    (path,) = shards(tmp_path)
    assert is_complete(path)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        ids = [m.job_id for _, ch, _, m in reader.iter_decoded_messages(topics=["/provenance"])]
    assert ids == [f"j{i}" for i in range(5)]
    assert read_metadata(tmp_path)["physim.run"] == {"run": "t"}


def test_rotation_by_size(tmp_path):
    _write(tmp_path, 20, max_bytes=2000).finish()
    assert len(shards(tmp_path)) >= 5
    assert sum(1 for m in iter_messages(tmp_path, {"/provenance"})) == 20


def test_committed_messages_survive_a_crash_and_recover(tmp_path):
    w = _write(tmp_path, 4)
    w.write("/provenance", pbm.Provenance(job_id="uncommitted"), 99 * 10**9)  # still in the open chunk
    (path,) = shards(tmp_path)
    # simulate kill -9: the file is left as is, and a partial record is appended
    w._file.flush()
    with open(path, "ab") as f:
        f.write(b"\x05garbage-partial-record")
    assert not is_complete(path)
    assert [m.message.job_id for m in iter_messages(tmp_path, {"/provenance"})] == ["j0", "j1", "j2", "j3"]
    kept = recover_shard(path)
    assert kept == 8 and is_complete(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == 8


def test_bytesio_round_trip():
    from mcap.writer import Writer
    from mcap_protobuf.schema import register_schema

    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    sid = register_schema(w, pbm.SceneState)
    ch = w.register_channel("/scene_state", "protobuf", sid)
    w.add_message(ch, 1, pbm.SceneState(scene_index=7).SerializeToString(), 1)
    w.finish()
    buf.seek(0)
    msgs = list(make_reader(buf, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert msgs[0][3].scene_index == 7


def test_schema_ids_are_per_shard(tmp_path):
    a = ShardWriter(tmp_path, metadata={})
    a.write("/provenance", pbm.Provenance(job_id="p"), 1)
    a.finish()
    b = ShardWriter(tmp_path, metadata={})
    b.write("/scene_state", pbm.SceneState(scene_index=3), 2)  # schema id 1 in this file is another type
    b.finish()
    got = [(m.topic, type(m.message).__name__) for m in iter_messages(tmp_path)]
    assert got == [("/provenance", "Provenance"), ("/scene_state", "SceneState")]


def test_recovery_keeps_attachments_and_commit_fsyncs_them(tmp_path):
    from factory.store.reader import latest_checkpoint_bytes

    w = _write(tmp_path, 2)
    w.attach("checkpoint-0000007.pt", "application/x-pytorch", b"PK weights")
    assert w.dirty  # an attachment alone makes commit() flush and fsync
    w.commit()
    (path,) = shards(tmp_path)
    crashed = path.read_bytes()  # the process dies here: no footer
    w.finish()
    path.write_bytes(crashed)
    assert not is_complete(path)
    recover_shard(path)
    assert is_complete(path)
    assert latest_checkpoint_bytes(tmp_path) == ("checkpoint-0000007.pt", b"PK weights")
    assert sum(1 for _ in iter_messages(tmp_path, {"/provenance"})) == 2


def test_summary_lists_failed_jobs_with_and_without_a_failure_record(tmp_path):
    from factory.queue.jobs import JobTable, NewJob
    from factory.store.dataset import summarize

    table = JobTable(tmp_path / "jobs.sqlite", max_attempts=1)
    table.add([NewJob("simulate-000000", "simulate", 0, 0, b""), NewJob("simulate-000001", "simulate", 1, 0, b"")])
    for j in ("simulate-000000", "simulate-000001"):
        table.fail_attempt(j, f"{j} went wrong", fatal=True)
    table.close()
    w = _write(tmp_path, 1)
    w.write("/failures", pbm.JobFailure(job_id="simulate-000000", kind="simulate", attempts=1, error="recorded"), 5 * 10**9)
    w.finish()
    failed = {f["job_id"]: f["error"] for f in summarize(tmp_path)["failed_jobs"]}
    assert failed == {"simulate-000000": "recorded", "simulate-000001": "simulate-000001 went wrong"}


def test_a_result_is_stored_wholly_or_not_at_all(tmp_path):
    """A crash while a large result (several chunks' worth of views) is being written, before its
    commit: nothing of it is in the file, so no view is there without its provenance."""
    import numpy as np

    w = _write(tmp_path, 1)  # result 0, committed
    rng = np.random.default_rng(0)
    for view in range(3):  # result 1: 3 x 2 MiB of incompressible views, then its provenance
        w.write(f"/cam{view}/rgb", CompressedImage(format="png", data=rng.bytes(2 * 1024 * 1024)), 2 * 10**9)
    w.write("/provenance", pbm.Provenance(job_id="j1", index=1), 2 * 10**9)
    (path,) = shards(tmp_path)
    crashed = path.read_bytes()  # kill -9 here: before commit()
    w.commit()
    w.finish()
    path.write_bytes(crashed)
    recover_shard(path)
    topics = [(m.topic, m.log_time_ns) for m in iter_messages(tmp_path)]
    assert [t for t in topics if t[1] == 2 * 10**9] == []  # neither views nor provenance of result 1
    assert ("/provenance", 10**9) in topics and ("/cam0/rgb", 10**9) in topics  # result 0 intact


def test_settle_steps_distribution():
    from factory.store.dataset import steps_distribution

    d = steps_distribution([300, 348, 2400, 480, 2400], unsettled=2)
    assert d == {"scenes": 5, "median": 480.0, "p90": 2400.0, "max": 2400, "mean": 1185.6, "at_bound_unsettled": 2}
    assert steps_distribution([], 0) == {"scenes": 0}


def test_a_time_range_reads_only_its_chunks(tmp_path, monkeypatch):
    """A time range is read through the store's index: one scene of 200 costs a small share of
    the file (a full scan per view made training through the store quadratic), in the shard
    still being written as in the finished one (tests/unit/test_store_index.py: the same cost in
    a run of any size)."""
    import builtins
    import random

    rnd = random.Random(1)
    w = ShardWriter(tmp_path, metadata={"physim.run": {"run": "t"}})
    for i in range(200):  # incompressible images, as real ones are
        w.write("/provenance", pbm.Provenance(job_id=f"j{i}", index=i), (i + 1) * 10**9)
        w.write("/cam0/rgb", CompressedImage(format="png", data=rnd.randbytes(20_000)), (i + 1) * 10**9)
        w.commit()
    open_ranged = [m.message.job_id for m in iter_messages(tmp_path, {"/provenance"}, start_ns=57 * 10**9, end_ns=57 * 10**9 + 1)]
    assert open_ranged == ["j56"]  # still open
    w.finish()
    (path,) = shards(tmp_path)
    size = path.stat().st_size
    read = [0]
    real_open = builtins.open

    class Counting(io.FileIO):
        def read(self, n=-1):
            data = super().read(n)
            read[0] += len(data)
            return data

        def readinto(self, b):
            n = super().readinto(b)
            read[0] += n or 0
            return n

    def counting_open(file, mode="r", *a, **kw):
        if str(file) == str(path) and mode == "rb":
            return io.BufferedReader(Counting(file, "rb"))
        return real_open(file, mode, *a, **kw)

    monkeypatch.setattr(builtins, "open", counting_open)
    got = [(m.topic, m.message.job_id if m.topic == "/provenance" else None)
           for m in iter_messages(tmp_path, start_ns=57 * 10**9, end_ns=57 * 10**9 + 1)]
    assert got == [("/provenance", "j56"), ("/cam0/rgb", None)]
    assert 0 < read[0] < size * 0.05, f"read {read[0]} of {size} bytes for one scene of 200"
    read[0] = 0
    assert sum(1 for _ in iter_messages(tmp_path, {"/provenance"})) == 200  # unranged: everything
    assert read[0] >= size * 0.9


def _labelled(folder: Path, scenes: range, *, max_bytes: int = 3000, w: ShardWriter | None = None) -> ShardWriter:
    """Views with labels and scene states, over several shards."""
    w = w or ShardWriter(folder, metadata={"physim.run": {"run": "t"}}, max_bytes=max_bytes)
    for i in scenes:
        ns = (i + 1) * 10**9
        objs = [pbm.ObjectLabel(class_name=c, px_count_visib=10 + k, px_count_all=20, visib_fract=(10 + k) / 20,
                                low_visibility=k == 0) for k, c in enumerate(("duck", "mug")[: 1 + i % 2])]
        w.write("/cam0/labels", pbm.ViewLabels(scene_index=i, view_index=0, objects=objs), ns)
        w.write("/cam0/rgb", CompressedImage(format="png", data=bytes(500)), ns)
        w.write("/scene_state", pbm.SceneState(scene_index=i, settle_steps=100 + i, settled=i % 3 != 0), ns)
        w.commit()
    return w


def test_summaries_of_finished_shards_are_kept_and_add_up(tmp_path):
    """inspect's summary, read once per finished shard and then from the kept per-shard
    statistics, equals the summary of every message read again; a rewritten shard is read anew;
    the shard being written is always read."""
    from factory.store.dataset import _shard_stats, summarize

    w = _labelled(tmp_path, range(11))
    w.max_bytes = 10**9  # the shard the last scene goes to stays open
    _labelled(tmp_path, range(11, 12), w=w)
    first = summarize(tmp_path)  # the last shard is still open: read, not kept
    finished = [p for p in shards(tmp_path) if is_complete(p)]
    assert len(finished) >= 2 and len(finished) < len(shards(tmp_path))
    assert sorted(p.name for p in tmp_path.glob(".*.summary.json")) == sorted(f".{p.name}.summary.json" for p in finished)
    assert first["scenes_rendered"] == 12 and first["images"] == 12 and first["scenes_settled"] == 12
    assert first["instances_per_class"] == {"duck": 12, "mug": 6} and first["low_visibility_labels"] == 12
    assert first["settle_steps"]["scenes"] == 12 and first["settle_steps"]["at_bound_unsettled"] == 4
    assert sum(first["visib_fract_histogram"]) == 18
    assert abs(first["mean_visib_fract"] - (12 * 0.5 + 6 * 0.55) / 18) < 1e-12
    w.finish()
    # a kept summary that is wrong shows (it is used), and one whose shard changed is not used
    victim = finished[0]
    cache = victim.with_name(f".{victim.name}.summary.json")
    import json

    kept = json.loads(cache.read_text())
    assert kept["stats"] == json.loads(json.dumps(_shard_stats(victim)))
    kept["stats"]["low_visibility"] += 1000
    cache.write_text(json.dumps(kept))
    assert summarize(tmp_path)["low_visibility_labels"] == 1012
    import os

    os.utime(victim, ns=(victim.stat().st_atime_ns, victim.stat().st_mtime_ns + 1))
    again = summarize(tmp_path)
    assert again["low_visibility_labels"] == 12
    assert {k: v for k, v in again.items() if k != "shards"} == {k: v for k, v in first.items() if k != "shards"}
