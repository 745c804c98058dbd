"""The refusal counter (factory.queue.refusals): every refusal it reads reaches the counts
file soon after, even when zenoh logs nothing more."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LINE = b"2026-12-17T10:00:00Z TRACE zenoh::net::routing::interceptor::access_control: Username(reader) is unauthorized to Query (ingress) on factory/v1/small/claim/simulate\n"


def read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def test_the_last_refusals_are_written_when_the_log_goes_quiet(tmp_path: Path) -> None:
    counts = tmp_path / "refusals.json"
    child = subprocess.Popen([sys.executable, "-m", "factory.queue.refusals", str(counts)], cwd=ROOT,
                             stdin=subprocess.PIPE, stdout=subprocess.DEVNULL)
    try:
        assert child.stdin is not None
        child.stdin.write(LINE)
        child.stdin.flush()
        while read(counts).get("acl_denied_query_claim") != 1:  # written at once (the first write)
            time.sleep(0.002)
        child.stdin.write(LINE + LINE)  # within 0.1 s of that write: these wait for the next one
        child.stdin.flush()
        deadline = time.monotonic() + 5.0
        got: dict = {}
        while time.monotonic() < deadline:
            got = read(counts)
            if got.get("acl_denied_query_claim") == 3:
                break
            time.sleep(0.05)
        assert got == {"acl_denied_query_claim": 3}  # stdin still open: nothing else would flush them
    finally:
        child.stdin.close()  # type: ignore[union-attr]
        child.wait(timeout=10)
    assert json.loads(counts.read_text()) == {"acl_denied_query_claim": 3}
