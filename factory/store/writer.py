"""MCAP shard writer: chunked, zstd-compressed, rotated by size, fsynced per commit."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

SHARD_GLOB = "shard-*.mcap"
CHUNK_ONLY_AT_COMMIT = 1 << 40


class ShardWriter:
    """Append-only writer over a folder of shards. `commit()` makes everything written so far
    durable (chunk closed, flushed, fsynced): only then is a result acknowledged."""

    def __init__(self, folder: Path, *, metadata: dict[str, dict[str, str]], max_bytes: int = 256 * 1024 * 1024) -> None:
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

    def write(self, topic: str, message: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        if self._writer is None:
            self._open()
        assert self._writer is not None
        type_name = type(message).DESCRIPTOR.full_name
        if topic not in self._channels:
            if type_name not in self._schemas:
                self._schemas[type_name] = register_schema(self._writer, type(message))
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=self._schemas[type_name])
        self.dirty = True
        self._writer.add_message(self._channels[topic], log_time=log_time_ns, data=message.SerializeToString(),
                                 publish_time=publish_time_ns if publish_time_ns is not None else log_time_ns)

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        if self._writer is None:
            self._open()
        assert self._writer is not None
        now = time.time_ns()
        self.dirty = True  # commit() must fsync it
        self._writer.add_attachment(now, now, name, media_type, data)

    def commit(self) -> None:
        if self._writer is None or not self.dirty:
            return
        self._writer.flush()
        os.fsync(self._file.fileno())
        self.dirty = False
        if self._file.tell() >= self.max_bytes:
            self.finish()

    def finish(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
        self._writer = None
        self._file = None
