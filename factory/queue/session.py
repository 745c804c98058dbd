"""One place that turns mode/connect/listen flags into a zenoh.Config."""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

# zenoh's shared memory is off unless a config file sets it: with it, a router maps (and locks)
# every local peer's 16 MiB pool for the rest of its life, so a coordinator grew with every worker
# process that sent it results (eclipse-zenoh/zenoh#2787), and a killed process left its segments
# in /dev/shm. Without it local payloads go over loopback TCP.
SHARED_MEMORY = "transport/shared_memory"


def make_config(*, mode: str = "peer", connect: Sequence[str] = (), listen: Sequence[str] = (),
                config_file: str | None = None, multicast: bool = False) -> zenoh.Config:
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    # Always explicit: the default listens on every interface.
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    if conf.get_json(SHARED_MEMORY) == zenoh.Config().get_json(SHARED_MEMORY):  # a config file that sets it decides
        conf.insert_json5(f"{SHARED_MEMORY}/enabled", "false")
    return conf


def payload_len(obj: object) -> int:
    """Size of a query's or sample's payload, read without copying it."""
    p = getattr(obj, "payload", None)
    return 0 if p is None else len(p)


def payload_bytes(obj: object) -> bytes:
    """Bytes of a query's or sample's payload (b"" when absent)."""
    p = getattr(obj, "payload", None)
    return b"" if p is None else p.to_bytes()
