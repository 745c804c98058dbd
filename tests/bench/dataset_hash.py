"""Content hashes of the datasets the example configurations make, for checking that a change keeps them.

Runs `factory up` on each example with a few scenes and hashes every stored message per topic
(topic, log time, bytes) with the raw MCAP reader, so it reads any version of the code the same
way. Topics that record how the run went rather than what it made (provenance: worker ids, wall
times) are listed apart. Prints one JSON object: {config: {"dataset": sha256, "topics": {...}}}.

    python tests/bench/dataset_hash.py [--scenes 3] [--workers 2] [--out DIR] [examples/tabletop.toml ...]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ["examples/tabletop.toml", "examples/lmo.toml", "examples/apc_shelf.toml"]
RUN_RECORDS = {"/provenance", "/failures"}


def topic_hashes(run: Path) -> dict[str, str]:
    """sha256 per topic over its messages sorted by (log time, bytes): shard order and worker count drop out."""
    per_topic: dict[str, list[tuple[int, bytes]]] = {}
    for shard in sorted(run.rglob("*.mcap")):
        with open(shard, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                per_topic.setdefault(channel.topic, []).append((message.log_time, message.data))
    out = {}
    for topic, msgs in sorted(per_topic.items()):
        h = hashlib.sha256()
        for log_time, data in sorted(msgs):
            h.update(log_time.to_bytes(8, "little") + len(data).to_bytes(8, "little") + data)
        out[topic] = f"{h.hexdigest()[:16]} ({len(msgs)})"
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="*", default=EXAMPLES)
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temporary folder)")
    args = ap.parse_args()
    base = args.out or Path(tempfile.mkdtemp(prefix="dataset-hash-"))
    result = {}
    for cfg in args.configs:
        out = base / Path(cfg).stem
        subprocess.run([sys.executable, "-m", "factory.cli", "up", "--config", cfg, "--workers", str(args.workers),
                        "--scenes", str(args.scenes), "--out", str(out)], cwd=ROOT, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        topics = topic_hashes(out)
        made = {t: h for t, h in topics.items() if t not in RUN_RECORDS}
        result[Path(cfg).stem] = {"dataset": hashlib.sha256(json.dumps(made, sort_keys=True).encode()).hexdigest(),
                                  "topics": made, "run_records": {t: h for t, h in topics.items() if t in RUN_RECORDS}}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
