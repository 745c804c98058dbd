"""The store's persistent index: `store-index.sqlite` in a run folder says, for every second of
log time (a scene: `layout.scene_log_time_ns`), which chunks of which shards hold its
messages, and which views each scene has. A read of one scene or view seeks to those chunks
and decompresses them alone, so it costs the same in a run of 10 or 100,000 scenes, while the
run is being written as after.

The shards stay the dataset: the index can always be made again from them. `ShardWriter`
adds each commit's chunk after the chunk is fsynced (so the index never names bytes that are not
durable); a reader also scans whatever a shard holds beyond the bytes the index covers (a crash
between the shard's fsync and the index's commit, a run written before the index existed), and
a finished shard that the index does not cover is indexed once, on first read. A shard
rewritten by `recover_shard` is indexed again from its new bytes. A folder whose index cannot be
opened (read-only, damaged) is read by scanning, as before.
"""

from __future__ import annotations

import logging
import sqlite3
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Schema

from factory.store.layout import SECOND, SHARD_GLOB, is_complete, shards, view_key
from factory.store.mcap_records import MAGIC_LEN, StaleIndex, chunk_messages, read_chunk, records

INDEX_NAME = "store-index.sqlite"
INDEX_VERSION = 1  # of the tables below: an index of another version is made again from the shards
log = logging.getLogger("physim.store")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS shards(name TEXT PRIMARY KEY, bytes INTEGER NOT NULL, complete_size INTEGER, complete_mtime INTEGER);
CREATE TABLE IF NOT EXISTS channels(shard TEXT NOT NULL, id INTEGER NOT NULL, topic TEXT NOT NULL, schema TEXT NOT NULL,
                                    PRIMARY KEY(shard, id));
CREATE TABLE IF NOT EXISTS seconds(second INTEGER NOT NULL, shard TEXT NOT NULL, offset INTEGER NOT NULL, length INTEGER NOT NULL,
                                   PRIMARY KEY(second, shard, offset));
CREATE TABLE IF NOT EXISTS views(scene INTEGER NOT NULL, view INTEGER NOT NULL, shard TEXT NOT NULL, PRIMARY KEY(scene, view, shard));
"""


@dataclass
class ChunkEntry:
    """What the index keeps of one chunk: where it is, which seconds and views it holds, and
    the channels (id -> topic, schema name) it registers."""
    offset: int
    length: int  # of the whole record, opcode and length included
    seconds: set[int] = field(default_factory=set)
    views: set[tuple[int, int]] = field(default_factory=set)
    channels: dict[int, tuple[str, str]] = field(default_factory=dict)


def scan_shard(path: Path, start: int = 0, known: dict[int, tuple[str, str]] | None = None) -> tuple[list[ChunkEntry], int]:
    """Index the chunks of a shard from byte `start` on (every chunk is decompressed once); the
    bytes covered. `known`: channels registered before `start`."""
    channels = dict(known or {})
    schemas: dict[int, str] = {}
    entries: list[ChunkEntry] = []
    covered = max(start, MAGIC_LEN)
    with open(path, "rb") as f:
        try:
            for pos, op, n in records(f, start, None):
                if op == Opcode.CHUNK:
                    e = ChunkEntry(pos, n)
                    for r in read_chunk(f, pos, n):
                        if isinstance(r, Schema):
                            schemas[r.id] = r.name
                        elif isinstance(r, Channel):
                            e.channels[r.id] = channels[r.id] = (r.topic, schemas.get(r.schema_id, ""))
                        elif isinstance(r, Message) and r.channel_id in channels:
                            e.seconds.add(r.log_time // SECOND)
                            v = view_key(channels[r.channel_id][0], r.log_time)
                            if v:
                                e.views.add(v)
                    entries.append(e)
                covered = pos + n
        except (McapError, EOFError, ValueError, struct.error):
            pass  # a damaged chunk ends what can be read of the shard, as for any reader
    return entries, covered


def _connect(folder: Path) -> sqlite3.Connection:
    """The index's connection; a file that is not an index (damaged) is made again: the shards
    hold everything it said."""
    path = folder / INDEX_NAME
    for attempt in range(2):
        con = sqlite3.connect(path, timeout=30.0, isolation_level=None, check_same_thread=False)
        try:
            con.execute("PRAGMA journal_mode=WAL")
            # the shards are the truth: an index commit lost with the machine is read from them
            # again, and a damaged index is made again (below)
            con.execute("PRAGMA synchronous=OFF")
            con.execute("PRAGMA wal_autocheckpoint=64")  # a small write-ahead log (256 KiB, not 4 MiB) beside the run
            con.execute(f"PRAGMA journal_size_limit={64 * 4096}")
            if con.execute("PRAGMA user_version").fetchone()[0] != INDEX_VERSION:
                con.execute("BEGIN IMMEDIATE")
                if con.execute("PRAGMA user_version").fetchone()[0] != INDEX_VERSION:  # another layout: made again
                    for table in ("shards", "channels", "seconds", "views"):
                        con.execute(f"DROP TABLE IF EXISTS {table}")
                    con.execute(f"PRAGMA user_version = {INDEX_VERSION}")
                con.execute("COMMIT")
            con.executescript(_SCHEMA)
            return con
        except sqlite3.DatabaseError as e:
            con.close()
            if attempt or isinstance(e, sqlite3.OperationalError):  # locked, read-only: not damage
                raise
            for p in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
                p.unlink(missing_ok=True)
    raise AssertionError("unreachable")


class IndexWriter:
    """The writer's side: one connection, one transaction per commit."""

    def __init__(self, folder: Path) -> None:
        self.con = _connect(folder)

    def add(self, shard: str, entries: Iterable[ChunkEntry], start: int, end: int) -> None:
        """The chunks found in bytes [start, end) of a shard. The bytes the index covers grow to
        `end` only where they reached `start`: what lies between is scanned by readers."""
        rows = list(entries)
        with self.con:
            self.con.execute("BEGIN")
            row = self.con.execute("SELECT bytes FROM shards WHERE name = ?", (shard,)).fetchone()
            covered = row[0] if row else MAGIC_LEN
            if start <= covered:
                covered = max(covered, end)
            for e in rows:
                self.con.executemany("INSERT OR IGNORE INTO channels VALUES (?, ?, ?, ?)",
                                     [(shard, i, t, s) for i, (t, s) in e.channels.items()])
                self.con.executemany("INSERT OR IGNORE INTO seconds VALUES (?, ?, ?, ?)",
                                     [(sec, shard, e.offset, e.length) for sec in e.seconds])
                self.con.executemany("INSERT OR IGNORE INTO views VALUES (?, ?, ?)", [(sc, v, shard) for sc, v in sorted(e.views)])
            self.con.execute("INSERT INTO shards(name, bytes) VALUES (?, ?) ON CONFLICT(name) DO UPDATE "
                             "SET bytes = excluded.bytes", (shard, covered))

    def finished(self, path: Path) -> None:
        """The shard is complete: its index rows stand for its final size and mtime."""
        st = path.stat()
        with self.con:
            self.con.execute("UPDATE shards SET complete_size = ?, complete_mtime = ? WHERE name = ?",
                             (st.st_size, st.st_mtime_ns, path.name))

    def forget(self, shard: str) -> None:
        with self.con:
            self.con.execute("BEGIN")
            for table in ("shards", "channels", "seconds", "views"):
                self.con.execute(f"DELETE FROM {table} WHERE {'name' if table == 'shards' else 'shard'} = ?", (shard,))

    def close(self) -> None:
        self.con.close()


def reindex_shard(path: Path) -> None:
    """Index a shard from scratch (after `recover_shard` rewrote it, or a finished shard changed)."""

    try:
        w = IndexWriter(path.parent)
    except sqlite3.Error:
        return
    try:
        w.forget(path.name)
        entries, covered = scan_shard(path)
        w.add(path.name, entries, 0, covered)
        if is_complete(path):
            w.finished(path)
    finally:
        w.close()


@dataclass
class _ShardView:
    """What the index says of one shard, with the tail beyond it scanned."""
    path: Path
    channels: dict[int, tuple[str, str]]
    tail: list[ChunkEntry]


class StoreIndex:
    """A reader's view of the index of one run folder (opened per request: cheap, and always
    current)."""

    def __init__(self, folder: Path) -> None:

        self.folder = folder
        self.con = _connect(folder)
        self.shards: dict[str, _ShardView] = {}
        for path in shards(folder):
            self.shards[path.name] = self._load(path)

    def _row(self, name: str) -> tuple[int, int | None, int | None]:
        row = self.con.execute("SELECT bytes, complete_size, complete_mtime FROM shards WHERE name = ?", (name,)).fetchone()
        return row or (0, None, None)

    def _channels(self, name: str) -> dict[int, tuple[str, str]]:
        return {i: (t, s) for i, t, s in self.con.execute("SELECT id, topic, schema FROM channels WHERE shard = ?", (name,))}

    def _load(self, path: Path) -> _ShardView:
        """What the index says of a shard, and the chunks past the bytes it covers. A finished
        shard that changed since (rewritten: its offsets moved) is indexed again; a finished one
        the index does not wholly cover is indexed once, for good."""

        st = path.stat()
        b, cs, cm = self._row(path.name)
        if cs is not None and (cs, cm) != (st.st_size, st.st_mtime_ns):
            reindex_shard(path)
            b, cs, cm = self._row(path.name)
        known = self._channels(path.name)
        tail: list[ChunkEntry] = []
        if (cs, cm) != (st.st_size, st.st_mtime_ns):
            tail, covered = scan_shard(path, b, known) if st.st_size > b else ([], b)
            for e in tail:
                known.update(e.channels)
            if is_complete(path):
                w = IndexWriter(self.folder)
                try:
                    w.add(path.name, tail, b, covered)
                    w.finished(path)
                finally:
                    w.close()
                tail = []
        return _ShardView(path, known, tail)

    def close(self) -> None:
        self.con.close()

    def __enter__(self) -> StoreIndex:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def views(self, first: int = 0, last: int = 2**63 - 1) -> dict[int, set[int]]:
        """{scene: views} of the stored scenes in [first, last]."""
        out: dict[int, set[int]] = {}
        for s, v, shard in self.con.execute("SELECT scene, view, shard FROM views WHERE scene BETWEEN ? AND ?", (first, last)):
            if shard in self.shards:  # (a shard removed from the folder takes its views with it)
                out.setdefault(s, set()).add(v)
        for sv in self.shards.values():
            for e in sv.tail:
                for s, v in e.views:
                    if first <= s <= last:
                        out.setdefault(s, set()).add(v)
        return out

    def chunks(self, first: int, last: int) -> list[tuple[str, int, int]]:
        """(shard, offset, length) of the chunks holding messages of seconds first..last, in file order."""
        found = set(self.con.execute("SELECT shard, offset, length FROM seconds WHERE second BETWEEN ? AND ?", (first, last)))
        for name, sv in self.shards.items():
            found.update((name, e.offset, e.length) for e in sv.tail if any(first <= sec <= last for sec in e.seconds))
        return sorted(f for f in found if f[0] in self.shards)

    def messages(self, start_ns: int, end_ns: int, topics: set[str] | None = None) -> list[tuple[str, int, str, bytes]]:
        """(topic, log_time, schema name, data) of the messages logged in [start_ns, end_ns). A
        shard whose chunks are not where the index says (rewritten behind its back) is indexed
        again and read once more."""
        seconds = (start_ns // SECOND, (end_ns - 1) // SECOND)
        by_shard: dict[str, list[tuple[int, int]]] = {}
        for shard, offset, length in self.chunks(*seconds):
            by_shard.setdefault(shard, []).append((offset, length))
        out: list[tuple[str, int, str, bytes]] = []
        for shard, chunks in by_shard.items():
            try:
                out += self._read(self.shards[shard], chunks, start_ns, end_ns, topics)
            except (StaleIndex, struct.error, ValueError, UnicodeDecodeError, MemoryError, zstandard.ZstdError) as e:
                sv = self.shards[shard]
                log.warning("%s: the store index does not match the shard (%s); indexed again", sv.path, e)
                reindex_shard(sv.path)
                self.shards[shard] = self._load(sv.path)
                again = [(o, n) for sh, o, n in self.chunks(*seconds) if sh == shard]
                out += self._read(self.shards[shard], again, start_ns, end_ns, topics)
        return out

    @staticmethod
    def _read(sv: _ShardView, chunks: list[tuple[int, int]], start_ns: int, end_ns: int,
              topics: set[str] | None) -> list[tuple[str, int, str, bytes]]:
        out = []
        with open(sv.path, "rb") as f:
            for offset, length in chunks:
                for channel_id, log_time, data in chunk_messages(f, offset, length, start_ns, end_ns, sv.channels):
                    if channel_id in sv.channels:
                        topic, schema = sv.channels[channel_id]
                        if topics is None or topic in topics:
                            out.append((topic, log_time, schema, data))
        return out


def open_index(folder: Path) -> StoreIndex | None:
    """The folder's index, or None where it cannot be opened or written (then scan) or the
    folder holds no shard (nothing to index: no index file is made in a folder that is no run)."""

    if not folder.is_dir() or next(folder.glob(SHARD_GLOB), None) is None:
        return None
    try:
        return StoreIndex(folder)
    except (sqlite3.Error, OSError):
        return None
