"""The raw MCAP record parsing the store index relies on, kept apart from it: walking a shard's
top-level records, finding its chunks, and reading the messages of one chunk without parsing
the rest. Every chunk's records are checked against the chunk's CRC (where its writer stored
one) before anything in them is used, so a flipped bit is an error, never a wrong message."""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from typing import Any

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Chunk, Message
from mcap.stream_reader import CRCValidationError, breakup_chunk

MAGIC_LEN = 8
RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length


class StaleIndex(Exception):
    """The index names a chunk the shard does not hold there (the shard was rewritten)."""


class CorruptChunk(ValueError):
    """A chunk's records do not match the CRC its writer stored."""


def records(f: Any, start: int, end: int | None) -> Iterator[tuple[int, int, int]]:
    """(offset, opcode, record length) of the whole records in [start, end) of an MCAP file
    (end None: to the end of the file); stops at a truncated record or the data section's end."""
    f.seek(0, io.SEEK_END)
    size = f.tell()
    end = size if end is None else min(end, size)
    pos = max(start, MAGIC_LEN)
    while pos + RECORD_HEAD.size <= end:
        f.seek(pos)
        opcode, length = RECORD_HEAD.unpack(f.read(RECORD_HEAD.size))
        if pos + RECORD_HEAD.size + length > end:
            return
        yield pos, opcode, RECORD_HEAD.size + length
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            return
        pos += RECORD_HEAD.size + length


def chunk_offsets(path: Any, start: int, end: int) -> list[tuple[int, int]]:
    """(offset, length) of the chunk records among the records of [start, end) of a shard."""
    with open(path, "rb") as f:
        return [(pos, n) for pos, op, n in records(f, start, end) if op == Opcode.CHUNK]


def _check_crc(crc: int, data: bytes, where: str) -> None:
    if crc and zlib.crc32(data) != crc:
        raise CorruptChunk(f"{where}: the chunk's records fail its CRC ({zlib.crc32(data):#010x}, stored {crc:#010x})")


def read_chunk(f: Any, offset: int, length: int) -> list[Any]:
    """The records inside the chunk at `offset` (Schema, Channel, Message), CRC checked."""
    f.seek(offset + RECORD_HEAD.size)
    chunk = Chunk.read(ReadDataStream(io.BytesIO(f.read(length - RECORD_HEAD.size))))
    try:
        return breakup_chunk(chunk, validate_crc=True)
    except CRCValidationError as exc:
        raise CorruptChunk(f"{getattr(f, 'name', '?')} at offset {offset}: the chunk's records fail its CRC ({exc})") from exc


def chunk_messages(f: Any, offset: int, length: int, start_ns: int, end_ns: int,
                   channels: dict[int, tuple[str, str]]) -> Iterator[tuple[int, int, bytes]]:
    """(channel id, log time, data) of the messages in [start_ns, end_ns) of the chunk at
    `offset`, without parsing the others (a commit's chunk may hold many scenes): the chunk is
    decompressed and CRC checked, each record's header read, and only the messages in range
    copied. Channels the chunk registers go into `channels`."""
    f.seek(offset)
    head = f.read(RECORD_HEAD.size)
    if len(head) < RECORD_HEAD.size or RECORD_HEAD.unpack(head) != (Opcode.CHUNK, length - RECORD_HEAD.size):
        raise StaleIndex(f"{getattr(f, 'name', '?')}: no chunk of {length} bytes at offset {offset}")
    body = f.read(length - RECORD_HEAD.size)
    uncompressed, crc, compression_len = struct.unpack_from("<QII", body, 16)
    compression = body[32:32 + compression_len].decode()
    at = 32 + compression_len
    (records_len,) = struct.unpack_from("<Q", body, at)
    raw = body[at + 8:at + 8 + records_len]
    if compression == "zstd":
        raw = zstandard.decompress(raw, max_output_size=uncompressed)
    elif compression:
        yield from ((r.channel_id, r.log_time, r.data) for r in read_chunk(f, offset, length)
                    if isinstance(r, Message) and start_ns <= r.log_time < end_ns)
        return
    _check_crc(crc, raw, f"{getattr(f, 'name', '?')} at offset {offset}")
    view = memoryview(raw)
    pos, end = 0, len(raw)
    while pos + RECORD_HEAD.size <= end:
        opcode, n = RECORD_HEAD.unpack_from(view, pos)
        body_at = pos + RECORD_HEAD.size
        if opcode == Opcode.MESSAGE:
            channel_id, _, log_time = struct.unpack_from("<HIQ", view, body_at)
            if start_ns <= log_time < end_ns:
                yield channel_id, log_time, bytes(view[body_at + 22:body_at + n])
        elif opcode == Opcode.CHANNEL:
            channel_id, _, topic_len = struct.unpack_from("<HHI", view, body_at)
            channels.setdefault(channel_id, (bytes(view[body_at + 8:body_at + 8 + topic_len]).decode(), ""))
        pos = body_at + n
