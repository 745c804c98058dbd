"""The store's persistent index: reads of a scene cost the same whatever the run's size, while
it is written and after; the index never says more than the shards, and whatever it misses
(a crash between a shard's fsync and the index's commit, a run written without it, a damaged
index, a shard rewritten by recovery) is found by reading the shards."""

from __future__ import annotations

import builtins
import io
import random
import shutil
import sqlite3
from pathlib import Path

import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from factory.store import index
from factory.store.dataset import read_index, read_scenes, read_view, read_views
from factory.store.index import INDEX_NAME, open_index
from factory.store.layout import is_complete, shards
from factory.store.reader import iter_messages, recover_shard
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm

VIEW_BYTES = 6_000  # incompressible, as real images are


def write_scene(w: ShardWriter, scene: int, views: int = 2, commit: bool = True) -> None:
    rnd = random.Random(scene)
    ns = (scene + 1) * 10**9
    for v in range(views):
        w.write(f"/cam{v}/labels", pbm.ViewLabels(scene_index=scene, view_index=v,
                                                   objects=[pbm.ObjectLabel(class_name="duck", px_count_visib=10 + v)]), ns)
        w.write(f"/cam{v}/rgb", CompressedImage(format="png", data=rnd.randbytes(VIEW_BYTES)), ns)
        w.write(f"/cam{v}/depth", RawImage(width=4, height=2, encoding="16UC1", data=rnd.randbytes(16)), ns)
        w.write(f"/cam{v}/mask", RawImage(width=4, height=2, encoding="16UC1", data=rnd.randbytes(16)), ns)
    w.write("/scene_state", pbm.SceneState(scene_index=scene, settle_steps=100 + scene), ns)
    if commit:
        w.commit()


def scanned(folder: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[dict, dict]:
    """The index and every scene's views as the shards alone give them (no index)."""
    with monkeypatch.context() as m:
        m.setattr(index, "open_index", lambda folder: None)
        idx = read_index(folder)
        views = {s: {k: v.SerializeToString() for k, v in vs.items()} for s, vs in read_scenes(folder, map(int, idx["scenes"]))}
    return idx, views


def indexed(folder: Path) -> tuple[dict, dict]:
    idx = read_index(folder)
    views = {s: {k: v.SerializeToString() for k, v in vs.items()} for s, vs in read_scenes(folder, map(int, idx["scenes"]))}
    return idx, views


class ByteCounter:
    """Bytes read from shard files (not the index) while installed."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.n = 0
        real_open = builtins.open
        counter = self

        class Counting(io.FileIO):
            def read(self, n=-1):  # type: ignore[no-untyped-def]
                data = super().read(n)
                counter.n += len(data)
                return data

            def readinto(self, b):  # type: ignore[no-untyped-def]
                n = super().readinto(b)
                counter.n += n or 0
                return n

        def counting_open(file, mode="r", *a, **kw):  # type: ignore[no-untyped-def]
            if str(file).endswith(".mcap") and mode == "rb":
                return io.BufferedReader(Counting(file, "rb"))
            return real_open(file, mode, *a, **kw)

        monkeypatch.setattr(builtins, "open", counting_open)


def test_a_scene_read_costs_the_same_in_a_small_and_a_large_run_while_it_is_written(tmp_path, monkeypatch):
    """The shard being written was scanned whole for every read (a 1,000-scene run did not
    answer in minutes): now a scene's read touches its own chunk, in a run of 20 scenes as in
    one of 400, open or finished, and gives what a scan of the shards gives."""
    costs = {}
    for n in (20, 400):
        folder = tmp_path / f"run{n}"
        w = ShardWriter(folder, metadata={})
        for s in range(n):
            write_scene(w, s)
        counter = ByteCounter(monkeypatch)
        for state in ("open", "finished"):
            counter.n = 0
            v = read_view(folder, 7, 1)
            assert v is not None and v.labels.scene_index == 7 and v.view_index == 1
            assert v.labels.objects[0].px_count_visib == 11
            costs[(n, state)] = counter.n
            w.finish()
        monkeypatch.undo()
        assert indexed(folder) == scanned(folder, monkeypatch)
    for state in ("open", "finished"):
        assert costs[(400, state)] == costs[(20, state)], costs
        assert costs[(20, state)] < 3 * (2 * VIEW_BYTES + 2_000), costs  # one scene's chunk, not the shard
    assert read_index(tmp_path / "run400")["scenes"]["399"] == [0, 1]


def test_the_index_over_many_shards_equals_a_scan_and_a_missing_scene_is_empty(tmp_path, monkeypatch):
    w = ShardWriter(tmp_path, metadata={"physim.run": {"run": "t", "class_names": '["duck"]'}}, max_bytes=40_000)
    for s in [0, 1, 2, 5, 8, 9, 10, 11, 12, 13, 40]:
        write_scene(w, s, views=1 + s % 3)
    assert len(shards(tmp_path)) >= 4 and not is_complete(shards(tmp_path)[-1])
    got = indexed(tmp_path)
    assert got == scanned(tmp_path, monkeypatch)
    assert got[0]["scenes"]["8"] == [0, 1, 2] and got[0]["class_names"] == ["duck"] and "3" not in got[0]["scenes"]
    assert read_views(tmp_path, 3) == {} and read_view(tmp_path, 40, 2) is None
    ranged = [m.message.scene_index for m in iter_messages(tmp_path, {"/scene_state"}, start_ns=9 * 10**9, end_ns=12 * 10**9)]
    assert ranged == [8, 9, 10]  # decoded, only the range, only the topic


def test_what_the_index_misses_is_read_from_the_shards(tmp_path, monkeypatch, caplog):
    """An index the writer had to give up (here: its commit fails once) leaves the later commits
    to the shards: they are found past the bytes the index covers, on the open shard and, once
    it is finished, indexed on first read."""
    w = ShardWriter(tmp_path, metadata={})
    for s in range(5):
        write_scene(w, s)

    def fail(*a, **kw):  # type: ignore[no-untyped-def]
        raise sqlite3.OperationalError("disk I/O error")

    with monkeypatch.context() as m:
        m.setattr(index.IndexWriter, "add", fail)
        write_scene(w, 5)
    write_scene(w, 6)
    assert "store index given up" in caplog.text
    assert indexed(tmp_path) == scanned(tmp_path, monkeypatch)
    assert read_view(tmp_path, 5, 0) is not None and sorted(map(int, read_index(tmp_path)["scenes"])) == list(range(7))
    w.finish()
    assert read_view(tmp_path, 6, 1) is not None and indexed(tmp_path) == scanned(tmp_path, monkeypatch)
    counter = ByteCounter(monkeypatch)
    assert read_view(tmp_path, 6, 0) is not None and counter.n < 3 * (2 * VIEW_BYTES + 2_000)  # indexed now


def test_a_folder_without_shards_gets_no_index_file(tmp_path):
    assert read_index(tmp_path)["scenes"] == {} and read_views(tmp_path, 0) == {}
    assert not (tmp_path / INDEX_NAME).exists()


def test_a_run_written_without_an_index_is_indexed_once_on_first_read(tmp_path, monkeypatch):
    w = ShardWriter(tmp_path, metadata={}, index=False)
    for s in range(30):
        write_scene(w, s)
    w.finish()
    assert not (tmp_path / INDEX_NAME).exists()
    counter = ByteCounter(monkeypatch)
    assert read_view(tmp_path, 3, 0) is not None
    first = counter.n
    counter.n = 0
    assert read_view(tmp_path, 29, 1) is not None
    assert (tmp_path / INDEX_NAME).exists() and counter.n * 10 < first  # the second read no longer scans
    monkeypatch.undo()
    assert indexed(tmp_path) == scanned(tmp_path, monkeypatch)


def test_a_damaged_or_unwritable_index_falls_back_to_the_shards(tmp_path, monkeypatch):
    w = ShardWriter(tmp_path, metadata={})
    for s in range(6):
        write_scene(w, s)
    w.finish()
    want = scanned(tmp_path, monkeypatch)
    (tmp_path / INDEX_NAME).write_bytes(b"not a database" * 100)
    assert indexed(tmp_path) == want  # made again from the shards
    con = sqlite3.connect(tmp_path / INDEX_NAME)
    con.execute("PRAGMA user_version = 0")  # an index of an older layout
    con.execute("DROP TABLE views")
    con.execute("CREATE TABLE views(scene INTEGER, view INTEGER)")
    con.commit()
    con.close()
    assert indexed(tmp_path) == want

    def read_only(*a, **kw):  # type: ignore[no-untyped-def]
        raise sqlite3.OperationalError("attempt to write a readonly database")

    monkeypatch.setattr(index, "_connect", read_only)  # a folder the reader may not write
    assert open_index(tmp_path) is None and indexed(tmp_path) == want


def test_a_shard_rewritten_by_recovery_is_indexed_again(tmp_path, monkeypatch):
    """Recovery rewrites a cut shard: its chunks move, and the index's old offsets must not be used."""
    w = ShardWriter(tmp_path, metadata={})
    for s in range(8):
        write_scene(w, s)
    write_scene(w, 8, commit=False)  # in the chunk being built when the process dies
    (path,) = shards(tmp_path)
    crashed = tmp_path.parent / "crashed"
    crashed.mkdir()
    shutil.copy(path, crashed / path.name)
    shutil.copy(tmp_path / INDEX_NAME, crashed / INDEX_NAME)
    for suffix in ("-wal", "-shm"):
        if (tmp_path / (INDEX_NAME + suffix)).exists():
            shutil.copy(tmp_path / (INDEX_NAME + suffix), crashed / (INDEX_NAME + suffix))
    recover_shard(crashed / path.name)
    assert is_complete(crashed / path.name)
    got = indexed(crashed)
    assert got == scanned(crashed, monkeypatch) and sorted(map(int, got[0]["scenes"])) == list(range(8))
    assert all(len(v) == 2 for v in got[1].values())


@pytest.mark.parametrize("finished", [True, False])
def test_a_shard_rewritten_behind_the_index_is_indexed_again(tmp_path, monkeypatch, caplog, finished):
    """A shard rewritten by something that does not know the index (here recovery with its
    reindexing switched off): a finished one shows by its size and mtime, a cut one by a chunk
    that is not where the index says; either is indexed again and reads stay right."""
    w = ShardWriter(tmp_path, metadata={})
    for s in range(8):
        write_scene(w, s)
    if finished:
        w.finish()
        assert read_view(tmp_path, 3, 1) is not None  # (read once as it was)
    (path,) = shards(tmp_path)
    before = path.read_bytes()
    with monkeypatch.context() as m:
        m.setattr(index, "reindex_shard", lambda path: None)
        recover_shard(path)  # the same messages, other offsets (another writer, another layout)
    assert path.read_bytes() != before
    got = indexed(tmp_path)
    assert got == scanned(tmp_path, monkeypatch) and sorted(map(int, got[0]["scenes"])) == list(range(8))
    assert read_view(tmp_path, 7, 1) is not None
    assert ("does not match the shard" in caplog.text) is not finished  # the cut one is found stale at its chunks


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_a_flipped_bit_in_a_chunk_fails_its_crc(tmp_path: Path, compression: str) -> None:
    """A chunk whose records no longer match its CRC is an error (CorruptChunk), never wrong
    messages: for the index's fast message path and for the full record parse alike."""
    from mcap.writer import CompressionType, Writer

    from factory.store.mcap_records import CorruptChunk, chunk_messages, chunk_offsets, read_chunk

    path = tmp_path / "shard-000000.mcap"
    payload = bytes(range(256)) * 8
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD if compression == "zstd" else CompressionType.NONE)
        w.start()
        sid = w.register_schema("raw", "none", b"")
        cid = w.register_channel("/raw", "none", sid)
        for t in range(3):
            w.add_message(cid, log_time=t, publish_time=t, data=payload)
        w.finish()
    ((offset, length),) = chunk_offsets(path, 0, path.stat().st_size)
    with open(path, "rb") as f:
        assert [d for _, _, d in chunk_messages(f, offset, length, 0, 10, {})] == [payload] * 3
        assert sum(r.__class__.__name__ == "Message" for r in read_chunk(f, offset, length)) == 3
    data = bytearray(path.read_bytes())
    if compression == "none":
        at = data.index(payload, offset) + 100  # a byte of a message, inside the chunk
    else:  # a field the CRC covers but zstd does not: the stored CRC itself
        at = offset + 9 + 24
    data[at] ^= 0x01
    path.write_bytes(bytes(data))
    with open(path, "rb") as f:
        with pytest.raises(CorruptChunk, match="CRC"):
            list(chunk_messages(f, offset, length, 0, 10, {}))
        with pytest.raises(CorruptChunk, match="CRC"):
            read_chunk(f, offset, length)
