"""Transport refusals counted: failed authentication (no, unknown or wrong credentials), failed
TLS handshakes (a plain-TCP or untrusted client on a TLS port) and access-control denials.

zenoh refuses these in its own (Rust) code and says so only in its log (on stdout), so a secure
coordinator sends its process's fd 1 through a small child process (this module's `main`) that forwards to stderr
what people should see, counts every refusal, logs each one (at most `MAX_LOGGED_PER_S` a
second, then a summary) and keeps the counts in a JSON file the coordinator's status reads.
The child holds no lock of the coordinator's, so a busy coordinator can never deadlock on its
own log; it exits when the coordinator's stdout closes.
"""

from __future__ import annotations

import json
import os
import re
import select
import subprocess
import sys
import time
from pathlib import Path

# zenoh's log filter: refusals are logged at these levels by these targets.
LOG_FILTER = ("warn,zenoh_transport::unicast::establishment::accept=debug,"
              "zenoh::net::routing::interceptor::access_control=trace")
PATTERNS = (
    ("auth_missing_credentials", b"UsrPwd extension - Recv InitSyn. Expected extension"),
    ("auth_unknown_user", b"UsrPwd extension - Recv OpenSyn. Invalid user"),
    ("auth_wrong_password", b"UsrPwd extension - Recv OpenSyn. Invalid password"),
    ("tls_handshake", b"zenoh_link_tls::unicast: received corrupt message"),
    ("tls_handshake", b"zenoh_link_tls::unicast: received fatal alert"),
    ("tls_handshake", b"zenoh_link_tls::unicast: Can not accept TLS connection"),
    ("tls_no_client_certificate", b"zenoh_link_tls::unicast: peer sent no certificates"),  # --mtls
)
_ACL = re.compile(rb" is unauthorized to (.+?) \((ingress|egress)\) on (\S+)")
_USER = re.compile(rb"Username\(([^)]*)\)")
_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
# zenoh checks a liveliness token's own key for liveliness queries and subscribers whenever a
# token is declared; the worker role may do neither, so every worker's token logs these two
# denials on its exact key. They are zenoh's checks, not a client's attempts: not counted (a
# spy's query or subscriber on the fleet names a wildcard, `alive/**`, and is).
_TOKEN_CHECKS = {"liveliness_query", "declare_liveliness_subscriber"}
_TOKEN_KEY = re.compile(r"factory/v1/[^/*$]+/alive/[^/*$]+/[^/*$]+")
MAX_LOGGED_PER_S = 20


def classify(line: bytes) -> tuple[str, str] | None:
    """(counter, detail) of a refusal line, None for any other line."""
    plain = _ANSI.sub(b"", line)
    if b" is unauthorized to " in plain:
        m = _ACL.search(plain)
        if m is None:
            return "acl_denied", plain.decode(errors="replace")[-200:]
        action, flow, key = (g.decode(errors="replace") for g in m.groups())
        u = _USER.search(plain)
        user = u.group(1).decode(errors="replace") if u else "?"
        parts = key.split("/")
        what = parts[3] if len(parts) > 3 and key.startswith("factory/v1/") else "other"
        verb = re.sub(r"[^a-z]+", "_", action.lower()).strip("_")
        if verb in _TOKEN_CHECKS and _TOKEN_KEY.fullmatch(key):
            return None
        return f"acl_denied_{verb}_{what}", f"user {user} {action} ({flow}) on {key}"
    for name, pat in PATTERNS:
        if pat in plain:
            return name, plain.decode(errors="replace").strip()[-200:]
    return None


def _forwarded(line: bytes) -> bool:
    """zenoh's debug and trace lines (every authorized message) are not shown."""
    plain = _ANSI.sub(b"", line[:80])
    return not (b" DEBUG " in plain or b" TRACE " in plain)


def main(counts_path: str) -> int:
    """Read the coordinator's stdout on stdin; forward it, count and log refusals."""
    out = sys.stdout.buffer
    counts: dict[str, int] = {}
    path = Path(counts_path)
    dirty, last_write, window, logged, suppressed = False, 0.0, int(time.time()), 0, 0
    buf = b""
    fd = sys.stdin.fileno()
    while True:
        if dirty and not select.select([fd], [], [], 0.1)[0]:  # quiet for 0.1 s: the last counts are written
            _write_counts(path, counts)
            dirty, last_write = False, time.monotonic()
            continue
        chunk = os.read(fd, 1 << 16)
        if not chunk:
            break
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for line in lines:
            hit = classify(line) if (b"unauthorized" in line or b"UsrPwd" in line or b"zenoh_link_tls" in line) else None
            if hit is not None:
                counts[hit[0]] = counts.get(hit[0], 0) + 1
                dirty = True
                now = int(time.time())
                if now != window:
                    if suppressed:
                        out.write(f"WARNING factory.security: {suppressed} more refusals not shown\n".encode())
                    window, logged, suppressed = now, 0, 0
                if logged < MAX_LOGGED_PER_S:
                    logged += 1
                    out.write(f"WARNING factory.security: refused ({hit[0]}): {hit[1]}\n".encode())
                else:
                    suppressed += 1
            elif _forwarded(line):
                out.write(line + b"\n")
        out.flush()
        if dirty and time.monotonic() - last_write > 0.1:
            _write_counts(path, counts)
            dirty, last_write = False, time.monotonic()
    if buf:
        out.write(buf)
    _write_counts(path, counts)
    return 0


def _write_counts(path: Path, counts: dict[str, int]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(counts, sort_keys=True))
    os.replace(tmp, path)


def read_counts(path: Path | None) -> dict[str, int]:
    if path is None:
        return {}
    try:
        return {str(k): int(v) for k, v in json.loads(path.read_text()).items()}
    except (FileNotFoundError, json.JSONDecodeError, ValueError, AttributeError):
        return {}


def start_counting(counts_path: Path) -> subprocess.Popen:
    """Route this process's fd 1 (where zenoh logs) through the counting child, which forwards
    it to stderr (the command's stdout is kept for its results), and turn on
    the zenoh log levels at which refusals are reported. Call once, before opening zenoh."""
    import zenoh

    counts_path.parent.mkdir(parents=True, exist_ok=True)
    _write_counts(counts_path, {})
    sys.stdout.flush()
    child = subprocess.Popen([sys.executable, "-m", "factory.queue.refusals", str(counts_path)],
                             stdin=subprocess.PIPE, stdout=os.dup(2), close_fds=True)  # logs go to stderr
    assert child.stdin is not None
    os.dup2(child.stdin.fileno(), 1)
    child.stdin.close()  # fd 1 is now the only write end: the child ends when this process does
    zenoh.init_log_from_env_or(LOG_FILTER)
    return child


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1]))
