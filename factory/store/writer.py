"""MCAP shard writer: chunked, zstd-compressed, rotated by size, fsynced per commit."""

from __future__ import annotations

import hashlib
import logging
import os
import sqlite3
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from factory.store.index import ChunkEntry, IndexWriter
from factory.store.layout import ATTACHMENTS_TOPIC, SECOND, SHARD_GLOB, view_key
from factory.store.mcap_records import chunk_offsets
from schemas import store_pb2

log = logging.getLogger("physim.store")
CHUNK_ONLY_AT_COMMIT = 1 << 40


class ShardWriter:
    """Append-only writer over a folder of shards. `commit()` makes everything written so far
    durable (chunk closed, flushed, fsynced): only then is a result acknowledged. Each commit's
    chunk then goes into the folder's persistent index (`factory.store.index`), which reads of
    one scene use; an index that cannot be written is given up (reads then scan).

    An attachment (a checkpoint) is atomic with the messages it is committed with: mcap writes
    attachments straight to the file, outside any chunk, so `attach` holds its bytes and puts a
    `StoredAttachment` naming them (name, size, SHA-256) into the open chunk; `commit` writes the
    held bytes just before that chunk. A crash between the two leaves bytes that no durable
    record names, which readers ignore (`reader.acknowledged_attachments`) and recovery drops."""

    def __init__(self, folder: Path, *, metadata: dict[str, dict[str, str]], max_bytes: int = 256 * 1024 * 1024,
                 index: bool = True) -> None:
        self.folder = folder
        self.metadata = metadata
        self.max_bytes = max_bytes
        folder.mkdir(parents=True, exist_ok=True)
        existing = sorted(folder.glob(SHARD_GLOB))
        self._next = (int(existing[-1].stem.split("-")[1]) + 1) if existing else 0
        self._file: Any = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.dirty = False  # messages written since the last commit
        self._use_index = index
        self._index: Any = None  # an IndexWriter while a shard is open
        self._pending: Any = None  # the index entry of the chunk being built
        self._indexed_end = 0
        self._held: list[tuple[int, str, str, bytes]] = []  # attachments of the open chunk, until commit
        self._last_log_time_ns = 0

    @property
    def current_path(self) -> Path | None:
        return Path(self._file.name) if self._file else None

    def _open(self) -> None:
        path = self.folder / f"shard-{self._next:05d}.mcap"
        self._next += 1
        self._file = open(path, "wb")  # noqa: SIM115 - owned until finish()
        # One chunk per commit, never a flush by size inside a result: a crash before commit() leaves
        # nothing of the uncommitted results in the file, so a result is stored wholly or not at all.
        self._writer = Writer(self._file, chunk_size=CHUNK_ONLY_AT_COMMIT, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="physim-factory")
        for name, data in self.metadata.items():
            self._writer.add_metadata(name, data)
        self._channels.clear()
        self._schemas.clear()
        self._pending = None
        self._indexed_end = 0  # the index covers this shard up to here (no chunk before the first commit)

    def write(self, topic: str, message: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        if self._writer is None:
            self._open()
        assert self._writer is not None
        type_name = type(message).DESCRIPTOR.full_name
        if topic not in self._channels:
            if type_name not in self._schemas:
                self._schemas[type_name] = register_schema(self._writer, type(message))
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=self._schemas[type_name])
            self._entry().channels[self._channels[topic]] = (topic, type_name)
        self.dirty = True
        if self._use_index:
            e = self._entry()
            e.seconds.add(log_time_ns // SECOND)
            if topic.endswith("/labels"):
                view = view_key(topic, log_time_ns)
                if view:
                    e.views.add(view)
        self._last_log_time_ns = log_time_ns
        self._writer.add_message(self._channels[topic], log_time=log_time_ns, data=message.SerializeToString(),
                                 publish_time=publish_time_ns if publish_time_ns is not None else log_time_ns)

    def attach(self, name: str, media_type: str, data: bytes, log_time_ns: int | None = None) -> None:
        """An attachment, stored with the next commit: its record goes into the open chunk now
        (logged at `log_time_ns`, by default that of the last message written: its result's)."""
        record = store_pb2.StoredAttachment(name=name, media_type=media_type, size=len(data), sha256=hashlib.sha256(data).digest())
        self.write(ATTACHMENTS_TOPIC, record, self._last_log_time_ns if log_time_ns is None else log_time_ns)
        self._held.append((time.time_ns(), name, media_type, data))

    def _write_held(self) -> None:
        """The held attachments, into the file before the chunk that names them."""
        assert self._writer is not None
        held, self._held = self._held, []
        for now, name, media_type, data in held:
            self._writer.add_attachment(now, now, name, media_type, data)

    def _entry(self) -> ChunkEntry:
        if self._pending is None:
            self._pending = ChunkEntry(0, 0)
        return self._pending

    def commit(self) -> None:
        if self._writer is None or not self.dirty:
            return
        start = self._file.tell()
        self._write_held()
        self._writer.flush()
        os.fsync(self._file.fileno())
        self.dirty = False
        self._add_to_index(start, self._file.tell())
        if self._file.tell() >= self.max_bytes:
            self.finish()

    def _add_to_index(self, start: int, end: int) -> None:
        """The chunk just made durable (the records of [start, end)) into the index."""
        pending, self._pending = self._pending, None
        if not self._use_index or pending is None:
            return
        path = Path(self._file.name)
        try:
            if self._index is None:
                self._index = IndexWriter(self.folder)
            found = chunk_offsets(path, start, end)
            entries = []
            for i, (offset, length) in enumerate(found):  # one chunk a commit (attachments are records of their own)
                entries.append(ChunkEntry(offset, length, pending.seconds, pending.views, pending.channels if i == 0 else {}))
            self._index.add(path.name, entries, self._indexed_end, end)
            self._indexed_end = end
        except (sqlite3.Error, OSError) as e:
            self._give_up_index(e)

    def _give_up_index(self, e: Exception) -> None:
        log.warning("%s: store index given up (%s); reads will scan the shards", self.folder, e)
        self._use_index = False
        if self._index is not None:
            self._index.close()
            self._index = None

    def finish(self) -> None:
        if self._writer is not None:
            self._write_held()  # finish() writes the open chunk, and with it their records
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            if self._index is not None:
                try:
                    self._index.finished(Path(self._file.name))
                    self._index.close()  # (no -wal / -shm files left beside a finished run)
                    self._index = None
                except (sqlite3.Error, OSError) as e:
                    self._give_up_index(e)
        self._writer = None
        self._file = None
