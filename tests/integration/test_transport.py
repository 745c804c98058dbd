"""The zenoh sessions the factory opens (`make_config`): local payloads go over loopback TCP,
not zenoh's shared memory, unless a zenoh config file sets shared memory itself."""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
from factory_helpers import free_endpoint  # noqa: E402

from factory.queue.session import SHARED_MEMORY, make_config  # noqa: E402

SHM = Path("/dev/shm")


def _segments() -> set[Path]:
    return set(SHM.glob("*.zenoh")) if SHM.is_dir() else set()


def _send_large(config_file: str | None) -> tuple[int, set[Path]]:
    """A router and a client (as a coordinator and a worker); the client puts 1 MB; the bytes
    the router received and the segments made meanwhile."""
    ep = free_endpoint()
    before = _segments()
    router = zenoh.open(make_config(mode="router", listen=[ep], config_file=config_file))
    got = threading.Event()
    size: list[int] = []
    sub = router.declare_subscriber("physim-test/large", lambda s: (size.append(len(s.payload)), got.set()))
    client = zenoh.open(make_config(mode="client", connect=[ep], config_file=config_file))
    try:
        for _ in range(50):  # until the route is up
            client.put("physim-test/large", b"x" * 1_000_000)
            if got.wait(0.1):
                break
        made = _segments() - before
    finally:
        client.close()
        sub.undeclare()
        router.close()
    return (size[0] if size else 0), made


def test_sessions_share_no_memory_by_default() -> None:
    assert json.loads(make_config().get_json(f"{SHARED_MEMORY}/enabled")) is False
    received, made = _send_large(None)
    assert received == 1_000_000
    assert not made, f"shared-memory segments made: {sorted(map(str, made))}"


def test_a_config_file_that_sets_shared_memory_decides(tmp_path: Path) -> None:
    conf = tmp_path / "zenoh.json5"
    conf.write_text(json.dumps({"transport": {"shared_memory": {"enabled": True, "transport_optimization": {"pool_size": 4 << 20}}}}))
    assert json.loads(make_config(config_file=str(conf)).get_json(f"{SHARED_MEMORY}/enabled")) is True
    received, made = _send_large(str(conf))
    assert received == 1_000_000
    if SHM.is_dir():  # zenoh put the large payload in its shared memory, as the file asked
        assert made
