"""Detector benchmarks (run on demand; prints JSON): train s/iteration and images/s (batch 4)
and inference ms/image for every arch, on 640x480 input downscaled to --min-size; CUDA (with
bf16 autocast, as training uses it) when present."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from factory.backends.detector.data import to_tensor  # noqa: E402
from factory.backends.detector.model import ARCHS, build_detector, device  # noqa: E402


def bench(arch: str, min_size: int, max_size: int, iters: int) -> dict:
    dev = device()
    rng = np.random.default_rng(0)
    pretrained = "imagenet" if arch.startswith("efficientnet_lite") else "none"
    model = build_detector(arch, 9, min_size=min_size, max_size=max_size, pretrained=pretrained).to(dev)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    images = [to_tensor(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)).to(dev) for _ in range(4)]
    targets = [{"boxes": torch.tensor([[100.0, 100, 220, 240], [300, 200, 380, 330]], device=dev),
                "labels": torch.tensor([1, 2], device=dev)} for _ in range(4)]
    model.train()
    times = []
    for i in range(iters + 1):
        t = time.perf_counter()
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dev.type == "cuda"):
            loss = sum(model(images, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t)
    model.eval()
    inf = []
    with torch.inference_mode():
        for i in range(iters + 1):
            t = time.perf_counter()
            model(images[:1])
            if dev.type == "cuda":
                torch.cuda.synchronize()
            if i:
                inf.append(time.perf_counter() - t)
    it = float(np.median(times))
    return {"arch": arch, "device": str(dev), "min_size": min_size, "train_s_per_iter_batch4": round(it, 3),
            "train_images_per_s": round(4 / it, 2), "inference_ms_per_image": round(1000 * float(np.median(inf)), 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--min-size", type=int, default=480)
    ap.add_argument("--max-size", type=int, default=640)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--arch", action="append", help="only these archs (default: all)")
    a = ap.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    print(json.dumps({"threads": torch.get_num_threads(), "results": [bench(x, a.min_size, a.max_size, a.iters) for x in (a.arch or ARCHS)]}))


if __name__ == "__main__":
    main()
