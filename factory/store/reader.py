"""Reading a run folder: every shard, also one still being written or cut short by a crash."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory

from factory.store.layout import SECOND, checkpoint_number, is_complete, shards


@dataclass(frozen=True)
class StoredMessage:
    topic: str
    log_time_ns: int
    schema: str
    data: bytes
    message: Any


INDEXED_SPAN_NS = 1000 * SECOND  # ranges of up to 1,000 scenes go through the index


def iter_messages(folder: Path, topics: set[str] | None = None, *, decode: bool = True,
                  start_ns: int | None = None, end_ns: int | None = None) -> Iterator[StoredMessage]:
    """Messages of every shard in file order, up to the last complete chunk of each; with a
    time range [start_ns, end_ns) of at most `INDEXED_SPAN_NS`, only those logged in it, read
    through the folder's persistent index (`factory.store.index`): only the chunks that hold the
    range are read, so a scene's views cost the same in a run of 10 or 100,000 scenes, while it
    is written as after. Without an index (a read-only folder) a finished shard is read through
    its summary's chunk index and one still being written is scanned."""
    if start_ns is not None and end_ns is not None and 0 < end_ns - start_ns <= INDEXED_SPAN_NS:
        from factory.store.index import open_index

        index = open_index(folder)
        if index is not None:
            with index:
                found = list(index.messages(start_ns, end_ns, topics))
            for topic, log_time, schema, data in found:
                yield StoredMessage(topic, log_time, schema, data, _decode(schema, data) if decode else None)
            return
    for path in shards(folder):
        yield from iter_shard(path, topics, decode=decode, start_ns=start_ns, end_ns=end_ns)


def _decode(schema: str, data: bytes) -> Any:
    """A message by its schema's name, as this process's class of it (None if it has none)."""
    from google.protobuf import descriptor_pool, message_factory

    import schemas.physim_pb2  # noqa: F401 - registers the project's types
    from factory.store import channels  # noqa: F401 - and the foxglove ones the store writes

    pool = descriptor_pool.Default()
    try:
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema)).FromString(data)
    except KeyError:
        pass
    if schema.startswith("foxglove."):
        import importlib

        try:
            importlib.import_module(f"foxglove_schemas_protobuf.{schema[9:]}_pb2")
            return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema)).FromString(data)
        except (ImportError, KeyError):
            pass
    return None


def iter_shard(path: Path, topics: set[str] | None = None, *, decode: bool = True,
               start_ns: int | None = None, end_ns: int | None = None) -> Iterator[StoredMessage]:
    """`iter_messages` of one shard file."""
    ranged = start_ns is not None or end_ns is not None
    factory = DecoderFactory()  # schema ids are per file, and the factory caches by id
    decoders: dict[int, Any] = {}
    with open(path, "rb") as f:
        seeking = ranged and is_complete(path)
        reader: Any = make_reader(f) if seeking else NonSeekingReader(f, record_size_limit=None)
        try:
            if seeking:
                found = reader.iter_messages(topics=sorted(topics) if topics else None, starting_at=start_ns,
                                             ending_before=end_ns, log_time_order=False)
            else:
                found = reader.iter_messages(log_time_order=False)
            for schema, channel, msg in found:
                if topics is not None and channel.topic not in topics:
                    continue
                if ranged and not ((start_ns is None or msg.log_time >= start_ns) and (end_ns is None or msg.log_time < end_ns)):
                    continue
                decoded = None
                if decode and schema is not None:
                    if schema.id not in decoders:
                        decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
                    decoded = decoders[schema.id](msg.data)
                yield StoredMessage(channel.topic, msg.log_time, schema.name if schema else "", msg.data, decoded)
        except (McapError, EOFError, ValueError):
            return  # truncated tail: everything before it was returned


def latest_checkpoint_bytes(folder: Path) -> tuple[str, bytes] | None:
    """The newest `checkpoint-<step>.pt` attachment of a run (name, bytes), unparsed."""
    best: tuple[int, str, bytes] | None = None
    for path in shards(folder):
        with open(path, "rb") as f:
            try:
                for att in NonSeekingReader(f, record_size_limit=None).iter_attachments():
                    step = checkpoint_number(att.name)
                    if step is not None:
                        if best is None or step >= best[0]:
                            best = (step, att.name, att.data)
            except (McapError, EOFError, ValueError):
                continue  # truncated tail
    return None if best is None else (best[1], best[2])


def read_metadata(folder: Path) -> dict[str, dict[str, str]]:
    for path in shards(folder):
        if is_complete(path):
            with open(path, "rb") as f:
                try:
                    return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
                except McapError:
                    continue
    return {}


def recover_shard(path: Path) -> int:
    """Rewrite a shard cut short by a crash into a complete, indexed file; returns messages kept."""
    tmp = path.with_suffix(".recovering")
    kept = 0
    with open(path, "rb") as src, open(tmp, "wb") as dst:
        writer = Writer(dst, compression=CompressionType.ZSTD)
        writer.start(profile="", library="physim-factory (recovered)")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        from mcap.records import Attachment, Channel, Message, Metadata, Schema

        try:
            for record in StreamReader(src, skip_magic=False, record_size_limit=None).records:
                if isinstance(record, Schema):
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channels[record.id] = writer.register_channel(record.topic, record.message_encoding, schemas.get(record.schema_id, 0), record.metadata)
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(channels[record.channel_id], record.log_time, record.data, record.publish_time, record.sequence)
                    kept += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
                elif isinstance(record, Attachment):  # checkpoints: a train job's only artifact
                    writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
        except (McapError, EOFError, ValueError):
            pass
        writer.finish()
        dst.flush()
        os.fsync(dst.fileno())
    os.replace(tmp, path)
    from factory.store.index import reindex_shard

    reindex_shard(path)  # its chunks moved
    return kept
