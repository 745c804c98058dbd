"""Reading a run folder: every shard, also one still being written or cut short by a crash."""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory

from factory.store.layout import ATTACHMENTS_TOPIC, SECOND, checkpoint_number, is_complete, shards
from schemas import store_pb2

log = logging.getLogger("physim.store")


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

    import factory.store.channels  # noqa: F401 - and the foxglove ones the store writes
    import schemas.physim_pb2  # noqa: F401 - registers the project's types
    import schemas.store_pb2  # noqa: F401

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


def _attachment_key(name: str, data: bytes) -> tuple[str, int, bytes]:
    return name, len(data), hashlib.sha256(data).digest()


def _stored_key(data: bytes) -> tuple[str, int, bytes] | None:
    """What a `StoredAttachment` record names (None: not one)."""
    try:
        r = store_pb2.StoredAttachment.FromString(data)
    except Exception:  # noqa: BLE001 - protobuf raises its own DecodeError
        return None
    return r.name, r.size, r.sha256


def _acknowledge(records: Iterator[Any], dropped: list[str] | None = None) -> Iterator[Any]:
    """The records of one shard in file order, up to a truncated tail, with each attachment held
    back until the record that names it (in the chunk of its result, after it) is read, and
    never passed on where none does (its name then goes into `dropped`)."""
    topics: dict[int, str] = {}
    held: dict[tuple[str, int, bytes], Attachment] = {}
    try:
        for record in records:
            if isinstance(record, Attachment):
                held[_attachment_key(record.name, record.data)] = record
                continue
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message) and held and topics.get(record.channel_id) == ATTACHMENTS_TOPIC:
                key = _stored_key(record.data)
                if key is not None and key in held:
                    yield held.pop(key)
            yield record
    except (McapError, EOFError, ValueError):
        pass  # truncated tail: everything before it was passed on
    if dropped is not None:
        dropped.extend(k[0] for k in held)


def acknowledged_attachments(path: Path) -> Iterator[Attachment]:
    """The attachments of one shard that were committed with their result: each named by a
    `StoredAttachment` record (name, size, SHA-256) in a chunk after it. The bytes of one whose
    chunk never became durable (a crash in between) are no attachment for any reader."""
    with open(path, "rb") as f:
        for record in _acknowledge(StreamReader(f, skip_magic=False, record_size_limit=None).records):
            if isinstance(record, Attachment):
                yield record


def shard_checkpoint(path: Path) -> tuple[int, str, bytes] | None:
    """The newest acknowledged `checkpoint-<step>.pt` attachment of one shard (step, name,
    bytes); of equal steps the last one written."""
    best: tuple[int, str, bytes] | None = None
    for att in acknowledged_attachments(path):
        step = checkpoint_number(att.name)
        if step is not None and (best is None or step >= best[0]):
            best = (step, att.name, att.data)
    return best


def latest_checkpoint_bytes(folder: Path) -> tuple[str, bytes] | None:
    """The newest acknowledged `checkpoint-<step>.pt` attachment of a run (name, bytes), unparsed."""
    best: tuple[int, str, bytes] | None = None
    for path in shards(folder):
        found = shard_checkpoint(path)
        if found is not None and (best is None or found[0] >= best[0]):
            best = found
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


def read_config_dict(folder: Path) -> dict | None:
    """The resolved scene configuration a run was made with (SceneConfig's JSON as a dict), from
    its metadata; a `factory label` run's is unwrapped from beside its capture and box source.
    None where the run has none (an import)."""
    import json

    text = read_metadata(folder).get("physim.config", {}).get("config_json")
    if not text:
        return None
    d = json.loads(text)
    if "label" in d and "config" in d:  # factory label: the capture and box source beside the config
        d = d["config"]
    return d if isinstance(d, dict) else None


def recover_shard(path: Path) -> int:
    """Rewrite a shard cut short by a crash into a complete, indexed file; returns messages kept.
    Attachments are kept with their records (`acknowledged_attachments`); one whose result was
    lost is dropped, so the job that made it runs again and its attachment is stored once."""
    tmp = path.with_suffix(".recovering")
    kept = 0
    with open(path, "rb") as src, open(tmp, "wb") as dst:
        writer = Writer(dst, compression=CompressionType.ZSTD)
        writer.start(profile="", library="physim-factory (recovered)")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        dropped: list[str] = []
        try:
            for record in _acknowledge(StreamReader(src, skip_magic=False, record_size_limit=None).records, dropped):
                if isinstance(record, Schema):
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channels[record.id] = writer.register_channel(record.topic, record.message_encoding, schemas.get(record.schema_id, 0), record.metadata)
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(channels[record.channel_id], record.log_time, record.data, record.publish_time, record.sequence)
                    kept += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
                elif isinstance(record, Attachment):  # (before its record, which goes into a chunk written later)
                    writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
        except (McapError, EOFError, ValueError):
            pass
        if dropped:
            log.warning("%s: dropped %d attachments whose results were lost (%s)", path.name, len(dropped), ", ".join(dropped)[:300])
        writer.finish()
        dst.flush()
        os.fsync(dst.fileno())
    os.replace(tmp, path)
    from factory.store.index import reindex_shard

    reindex_shard(path)  # its chunks moved
    return kept
