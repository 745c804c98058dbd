"""Pose-estimation labels from loose boxes on the real APC shelf scene (run on demand; prints JSON
and writes docs/results/label_robustness.png with --png): the ground-truth visible boxes loosened
to IoU 1.0 ... 0.5 with the truth (seeded), with 20% of them missing, and with a false box per view
on the unmodelled book (scored above the true box, so the cross-view consensus must reject it);
per level the (object, view) pairs labelled right, wrong and missed, and seconds per object.

    OMP_NUM_THREADS=1 .venv/bin/python tests/bench/bench_label_robustness.py [--levels 1,0.9,0.8,0.7,0.6,0.5] [--seeds 1] [--png]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))
from factory.experiments.robustness import APC_MODELLED, apc_capture, label_level  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--levels", default="1,0.9,0.8,0.7,0.6,0.5")
    ap.add_argument("--seeds", type=int, default=1, help="perturbation seeds per level")
    ap.add_argument("--png", action="store_true", help="write docs/results/label_robustness.png")
    a = ap.parse_args()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        cap = apc_capture(SHARED, Path(tmp))
        cases = [(float(x), 0.0, False) for x in a.levels.split(",")] + [(0.7, 0.2, False), (0.7, 0.0, True), (0.6, 0.2, False), (0.6, 0.0, True)]
        for iou, drop, false_book in cases:
            for seed in range(a.seeds):
                t = time.perf_counter()
                s = label_level(cap, iou, seed, drop=drop, false_book=false_book)
                s.update(iou=iou, drop=drop, false_book=false_book, seed=seed,
                         seconds_per_object=round((time.perf_counter() - t) / len(APC_MODELLED), 2))
                rows.append(s)
                print(json.dumps(s), file=sys.stderr)
    print(json.dumps({"scene": "apc/shelf-scene-0000", "rows": rows}, indent=1))
    if a.png:
        from factory.experiments.robustness import plot_curve

        plot_curve([r for r in rows if not r["drop"] and not r["false_book"]], ROOT / "docs" / "results" / "label_robustness.png")


if __name__ == "__main__":
    main()
