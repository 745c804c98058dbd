"""Job table benchmark (run on demand; prints JSON): the cost of a claim, a complete and a
lapsed-lease sweep with 1k, 10k and 100k jobs queued. Target: flat in the queue length."""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from factory.queue.jobs import JobTable, NewJob  # noqa: E402


def bench(n: int, claims: int = 500) -> dict:
    with tempfile.TemporaryDirectory() as d:
        t = JobTable(Path(d) / "jobs.sqlite")
        t.add([NewJob(f"render-{i:07d}", "render", i, i, b"") for i in range(n)])
        start = time.perf_counter()
        rows = [t.claim("render", "w", 30.0) for _ in range(claims)]
        claim_ms = 1000 * (time.perf_counter() - start) / claims
        start = time.perf_counter()
        for r in rows:
            t.complete(r.job_id)
        complete_ms = 1000 * (time.perf_counter() - start) / claims
        start = time.perf_counter()
        for _ in range(50):
            t.requeue_expired()
        sweep_ms = 1000 * (time.perf_counter() - start) / 50
        t.close()
    return {"queued": n, "claim_ms": round(claim_ms, 4), "complete_ms": round(complete_ms, 4), "lapsed_sweep_ms": round(sweep_ms, 4)}


if __name__ == "__main__":
    print(json.dumps({"job_table": [bench(n) for n in (1_000, 10_000, 100_000)]}, indent=2))
