"""Where a run's data lies: shard names, the index's name, and the mapping between a scene
and its log time (each scene at its own second, so Foxglove steps through scenes). The one
home of these conventions: writer, reader, index and the pipelines read them from here."""

from __future__ import annotations

import os
import re
from pathlib import Path

SHARD_GLOB = "shard-*.mcap"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SECOND = 1_000_000_000
VIEW_LABELS = re.compile(r"^/cam(\d+)/labels$")
ATTACHMENTS_TOPIC = "/attachments"  # a StoredAttachment per attachment, in the chunk of its result


def shards(folder: Path) -> list[Path]:
    """A run's MCAP shards in write order."""
    return sorted(p for p in folder.glob(SHARD_GLOB) if p.is_file())


def is_complete(path: Path) -> bool:
    """A finished MCAP file ends with the magic bytes after its footer."""
    try:
        with open(path, "rb") as f:
            f.seek(-len(MCAP_MAGIC), os.SEEK_END)
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def scene_log_time_ns(scene_index: int) -> int:
    """The log time of a scene's messages."""
    return (scene_index + 1) * SECOND


def scene_of(log_time_ns: int) -> int:
    """The scene a message belongs to by its log time (the inverse of `scene_log_time_ns`)."""
    return log_time_ns // SECOND - 1


def after_scenes_ns(num_scenes: int, offset_ns: int = 0) -> int:
    """A log time after every scene of a run of `num_scenes` (a run's closing records)."""
    return scene_log_time_ns(num_scenes) + offset_ns


def view_key(topic: str, log_time_ns: int) -> tuple[int, int] | None:
    """(scene, view) of a view's labels message; None for any other topic."""
    hit = VIEW_LABELS.match(topic)
    return (scene_of(log_time_ns), int(hit.group(1))) if hit else None


def checkpoint_name(number: int) -> str:
    """A checkpoint attachment's name: its step (a training run) or its round (self-learning)."""
    return f"checkpoint-{number:07d}.pt"


def checkpoint_number(name: str) -> int | None:
    """The number in a checkpoint attachment's name; None for any other attachment."""
    digits = name[len("checkpoint-"):-len(".pt")]
    return int(digits) if name.startswith("checkpoint-") and name.endswith(".pt") and digits.isdigit() else None
