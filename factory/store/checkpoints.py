"""The newest checkpoint of a run folder, kept between reads: a shard is scanned again only when
its size or modification time changed, so while nothing is written a read of the checkpoint (or
of its digest) costs one stat per shard instead of a pass over every shard's attachments."""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from factory.store.layout import shards
from factory.store.reader import shard_checkpoint


@dataclass(frozen=True)
class StoredCheckpoint:
    name: str  # checkpoint-<step>.pt
    sha256: str  # of `data`, hex
    data: bytes

    def digest(self) -> dict[str, Any]:
        """What names this checkpoint without its bytes (`store/read/checkpoint/digest`)."""
        return {"name": self.name, "sha256": self.sha256, "bytes": len(self.data)}


@dataclass(frozen=True)
class _Shard:
    """What one scan of a shard found: its newest checkpoint's step, name and sha256 (no bytes)."""

    signature: tuple[int, int]  # (size, mtime_ns) when it was scanned
    step: int | None = None
    name: str = ""
    sha256: str = ""


def _signature(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except FileNotFoundError:  # gone between the listing and here
        return None
    return st.st_size, st.st_mtime_ns


class CheckpointCache:
    """The newest acknowledged checkpoint of each folder asked for. Only the newest one's bytes
    are held (per folder); a folder is read under its own lock, so one folder's scan never
    holds up another's reads."""

    def __init__(self) -> None:
        self._shards: dict[Path, dict[str, _Shard]] = {}
        self._newest: dict[Path, StoredCheckpoint] = {}
        self._locks: dict[Path, threading.Lock] = {}
        self._guard = threading.Lock()

    def newest(self, folder: Path) -> StoredCheckpoint | None:
        folder = Path(folder)
        with self._guard:
            lock = self._locks.setdefault(folder, threading.Lock())
        with lock:
            return self._read(folder)

    def _read(self, folder: Path, again: bool = True) -> StoredCheckpoint | None:
        known = self._shards.get(folder, {})
        seen: dict[str, _Shard] = {}
        best: str | None = None  # the shard of the newest so far (of equal steps the later shard)
        fresh: bytes | None = None  # its bytes, where this pass scanned it
        for path in shards(folder):
            signature = _signature(path)
            if signature is None:
                continue
            entry, data = known.get(path.name), None
            if entry is None or entry.signature != signature:
                found = shard_checkpoint(path)
                entry = _Shard(signature) if found is None else _Shard(signature, found[0], found[1],
                                                                      hashlib.sha256(found[2]).hexdigest())
                data = None if found is None else found[2]
            seen[path.name] = entry
            if entry.step is not None and (best is None or entry.step >= (seen[best].step or 0)):
                best, fresh = path.name, data
        self._shards[folder] = seen
        if best is None:
            self._newest.pop(folder, None)
            return None
        entry = seen[best]
        held = self._newest.get(folder)
        if fresh is not None:
            held = StoredCheckpoint(entry.name, entry.sha256, fresh)
        elif held is None or (held.name, held.sha256) != (entry.name, entry.sha256):
            # the newest lies in a shard scanned before, whose bytes were not kept (a newer
            # checkpoint went: a rewritten shard): scan the folder afresh, which keeps them
            self._shards.pop(folder, None)
            self._newest.pop(folder, None)
            return self._read(folder, again=False) if again else None
        self._newest[folder] = held
        return held
