"""Where a running coordinator can be reached, noted in its run folder: `factory status` and
`factory cancel` without --connect find the coordinator a user started (`factory up` picks a
free port) instead of asking a fixed one."""

from __future__ import annotations

import json
import logging
import os
import socket
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("factory.coordinator")
ADDRESS_FILE = ".coordinator.json"  # in the run folder while its coordinator serves


@dataclass(frozen=True)
class NotedAddress:
    run: str
    folder: Path
    endpoints: tuple[str, ...]  # to connect to from this host
    secure: bool  # started with a zenoh config (TLS, credentials): a client needs its own


def local_endpoint(endpoint: str) -> str:
    """An endpoint to reach a listener from its own host: a wildcard address becomes loopback."""
    return endpoint.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def note_address(folder: Path, endpoints: list[str], *, secure: bool) -> None:
    """Write the run folder's address file (atomically: a reader never sees half of it)."""
    data = {"run": folder.name, "endpoints": [local_endpoint(e) for e in endpoints], "secure": secure,
            "pid": os.getpid(), "host": socket.gethostname()}
    tmp = folder / f"{ADDRESS_FILE}.{os.getpid()}.tmp"
    try:
        tmp.write_text(json.dumps(data))
        tmp.replace(folder / ADDRESS_FILE)
    except OSError as exc:  # only `factory status` without --connect misses it
        log.warning("could not note the coordinator's address in %s: %s", folder, exc)


def forget_address(folder: Path) -> None:
    """Remove the address file this process wrote (another process's is left alone)."""
    path = folder / ADDRESS_FILE
    try:
        if json.loads(path.read_text()).get("pid") == os.getpid():
            path.unlink()
    except (OSError, ValueError):
        pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    return True


def noted_addresses(out: Path, run: str = "*") -> list[NotedAddress]:
    """The live coordinators noted under the data folder `out` (a run folder itself, or the
    folder that holds run folders); `run` other than "*" keeps that run's. A note left by a
    process of this host that is gone (killed) is skipped."""
    out = Path(out)
    paths = [out / ADDRESS_FILE] + sorted(out.glob(f"*/{ADDRESS_FILE}"))
    found = []
    for path in paths:
        try:
            data = json.loads(path.read_text())
            endpoints = tuple(str(e) for e in data["endpoints"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if data.get("host") == socket.gethostname() and not _alive(int(data.get("pid", 0))):
            continue
        name = str(data.get("run", path.parent.name))
        if run not in ("*", name) or not endpoints:
            continue
        found.append(NotedAddress(name, path.parent, endpoints, bool(data.get("secure"))))
    return found
