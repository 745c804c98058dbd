"""Train a Faster R-CNN on runs (resumable, deterministic step batches) and predict with it (optionally with flip test-time augmentation)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchvision.ops import box_iou

from factory.backends.detector.checkpoint import checkpoint_bytes, latest_checkpoint
from factory.backends.detector.config import TrainConfig
from factory.backends.detector.data import Augment, RunSource, Sample, augment, to_samples, to_tensor
from factory.backends.detector.model import build_detector, check_arch, device, param_groups
from factory.errors import ConfigError, Fatal
from factory.store.layout import checkpoint_name
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm

Progress = Callable[[int, int, float, dict[str, float], float], None]


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up, then cosine decay to 5% of the base rate."""
    if step < warmup:
        return (step + 1) / warmup
    t = (step - warmup) / max(1, total - warmup)
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))












class StepBatches(torch.utils.data.Dataset):
    """Item k is the whole batch of step k: its images and augmentation come from
    rng(seed, k), so a resumed or multi-worker run sees exactly the same batches."""

    def __init__(self, samples: list[Sample], cfg: TrainConfig) -> None:
        self.samples, self.cfg, self.aug = samples, cfg, Augment(white_balance=cfg.white_balance)

    def __len__(self) -> int:
        return self.cfg.steps

    def __getitem__(self, step: int) -> tuple[list[torch.Tensor], list[dict[str, torch.Tensor]]]:
        rng = np.random.default_rng([self.cfg.seed, step])
        images, targets = [], []
        for i in rng.integers(0, len(self.samples), self.cfg.batch):
            s = self.samples[int(i)]
            img, boxes = augment(s, rng, self.aug) if self.cfg.augment else (s.image, s.boxes)
            images.append(to_tensor(img))
            targets.append({"boxes": torch.from_numpy(boxes).float().reshape(-1, 4), "labels": torch.from_numpy(s.labels)})
        return images, targets


def _batches(samples: list[Sample], cfg: TrainConfig, start: int, dev: torch.device) -> torch.utils.data.DataLoader:
    workers = cfg.loader_workers if cfg.loader_workers >= 0 else (4 if dev.type == "cuda" else 0)
    return torch.utils.data.DataLoader(StepBatches(samples, cfg), batch_size=None, sampler=range(start, cfg.steps),
                                       num_workers=workers, pin_memory=dev.type == "cuda",
                                       persistent_workers=False, prefetch_factor=2 if workers else None,
                                       # its own generator: making the iterator must not draw from the global
                                       # RNG, whose state a resumed run restores from the checkpoint
                                       generator=torch.Generator().manual_seed(cfg.seed + start))


def train(cfg: TrainConfig, sources: list[RunSource], out: Path, *, progress: Progress | None = None,
          init: Path | None = None) -> dict[str, Any]:
    """Train on `sources` into the training run `out` (resumed where it holds a checkpoint).
    `init`: a training run (or .pt file) whose newest weights the model starts from, with a fresh
    optimiser and schedule (fine-tuning); it must have the same classes and arch."""
    check_arch(cfg.arch, cfg.pretrained)
    classes: list[str] = []
    for s in sources:
        classes += [c for c in s.class_names() if c not in classes]
    samples: list[Sample] = [x for s in sources for x in to_samples(s, classes, min_visib_fract=cfg.min_visib_fract)]
    if not samples:
        raise Fatal("no training images in " + ", ".join(s.name for s in sources))
    dev = device()
    torch.manual_seed(cfg.seed)
    model = build_detector(cfg.arch, len(classes) + 1, min_size=cfg.min_size, max_size=cfg.max_size,
                           backbone_weights=cfg.backbone_weights, pretrained=cfg.pretrained,
                           trainable_from_block=cfg.trainable_from_block).to(dev)
    body_lr = cfg.backbone_lr if cfg.pretrained != "none" else cfg.lr
    groups = param_groups(model, cfg.lr, body_lr)
    params = [p for g in groups for p in g["params"]]
    opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg.warmup_steps, cfg.steps))
    start = 0
    resumed = latest_checkpoint(out) if out.exists() else None
    if resumed is not None:
        if resumed["classes"] != classes or resumed["args"]["arch"] != cfg.arch:
            raise ConfigError(str(out), "classes/arch", "the checkpoint here was trained on other classes or another arch")
        model.load_state_dict(resumed["model"])
        opt.load_state_dict(resumed["optimizer"])
        sched.load_state_dict(resumed["lr_scheduler"])
        torch.set_rng_state(resumed["torch_rng"])
        start = int(resumed["step"])
    elif init is not None:
        model.load_state_dict(_init_weights(init, classes, cfg.arch))
    writer = ShardWriter(out, metadata={"physim.train": {"args": json.dumps(asdict(cfg)), "classes": json.dumps(classes),
                                                          "data": json.dumps([s.name for s in sources]), "device": str(dev),
                                                          **({"init": str(init)} if init is not None else {})}})
    amp = cfg.amp and dev.type == "cuda"
    history: list[dict[str, float]] = []
    model.train()
    t0, last_loss = time.perf_counter(), float("nan")
    try:
        for step, (images, targets) in zip(range(start, cfg.steps), _batches(samples, cfg, start, dev)):
            images = [im.to(dev, non_blocking=True) for im in images]
            targets = [{k: v.to(dev, non_blocking=True) for k, v in t.items()} for t in targets]
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp):
                losses = model(images, targets)
            loss = sum(losses.values())
            terms = {k: float(v.detach()) for k, v in losses.items()}
            if not torch.isfinite(loss):
                raise Fatal(f"non-finite loss at step {step}: {terms}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.clip_norm)
            opt.step()
            sched.step()
            last_loss = float(loss.detach())
            done = step + 1
            ips = (done - start) * cfg.batch / (time.perf_counter() - t0)
            eta = (cfg.steps - done) * cfg.batch / ips if ips > 0 else 0.0
            if done % cfg.log_every == 0 or done == cfg.steps:
                msg = pbm.TrainMetrics(step=done, loss=last_loss, lr=float(sched.get_last_lr()[-1]), images_per_s=ips, eta_s=eta)
                msg.terms.update(terms)
                writer.write("/train/metrics", msg, done * 1_000_000)
                history.append({"step": done, "loss": last_loss})
            if progress:
                progress(done, cfg.steps, last_loss, terms, ips)
            if done % cfg.checkpoint_every == 0 or done == cfg.steps:
                ckpt = {"model": model.state_dict(), "optimizer": opt.state_dict(), "lr_scheduler": sched.state_dict(),
                        "args": asdict(cfg), "step": done, "classes": classes, "loss": last_loss,
                        "torch_rng": torch.get_rng_state()}
                writer.attach(checkpoint_name(done), "application/x-pytorch", checkpoint_bytes(ckpt))
                writer.commit()
    finally:
        writer.finish()
    seconds = time.perf_counter() - t0
    trained = (cfg.steps - start) * cfg.batch
    return {"classes": classes, "images": len(samples), "start_step": start, "steps": cfg.steps, "final_loss": last_loss,
            "init": str(init) if init is not None else None,
            "history": history, "seconds": round(seconds, 1), "device": str(dev),
            "images_per_s": round(trained / seconds, 3) if seconds > 0 and trained else 0.0}


def _init_weights(init: Path, classes: list[str], arch: str) -> dict[str, Any]:
    """The model weights of the newest checkpoint of `init` (a training run or a .pt file),
    refused where its classes or arch differ from the training's."""
    from factory.backends.detector.checkpoint import load_checkpoint_bytes

    init = Path(init)
    ckpt = latest_checkpoint(init) if init.is_dir() else (load_checkpoint_bytes(init.read_bytes(), str(init)) if init.is_file() else None)
    if ckpt is None:
        raise ConfigError(str(init), "init", "no checkpoint to start from (a training run folder or a .pt file)")
    if ckpt["classes"] != classes or ckpt["args"]["arch"] != arch:
        raise ConfigError(str(init), "init", f"its detector has classes {ckpt['classes']} and arch {ckpt['args']['arch']}; "
                                             f"this training has {classes} and {arch}")
    return ckpt["model"]


TTA = ("none", "flip")


@torch.inference_mode()
def predict(model: torch.nn.Module, images: list[np.ndarray], batch: int = 4, tta: str = "none") -> list[dict[str, np.ndarray]]:
    """Detections per image. `tta = "flip"`: the mirrored image too, its boxes mirrored back and
    fused with the plain pass's (fuse_flipped)."""
    if tta not in TTA:
        raise ConfigError("<predict>", "tta", f"{tta!r}; known: {', '.join(TTA)}")
    dev = next(model.parameters()).device
    model.eval()
    out = []
    for i in range(0, len(images), batch):
        for r in model([to_tensor(im).to(dev) for im in images[i:i + batch]]):
            out.append({k: v.cpu().numpy() for k, v in r.items()})
    if tta == "flip":
        flipped = predict(model, [np.ascontiguousarray(im[:, ::-1]) for im in images], batch)
        out = [fuse_flipped(a, b, im.shape[1]) for a, b, im in zip(out, flipped, images)]
    return out


def fuse_flipped(plain: dict[str, np.ndarray], flipped: dict[str, np.ndarray], width: int, iou: float = 0.55) -> dict[str, np.ndarray]:
    """One image's detections from the plain and the mirrored pass: the mirrored boxes mapped
    back; per class, a box of one pass that overlaps (IoU >= `iou`) one of the other is averaged
    with it, weighted by score, and keeps the higher score; the others are kept as they are.
    Ordered by score, as the model's own output."""
    fb = flipped["boxes"].astype(np.float64).copy()
    fb[:, [0, 2]] = width - fb[:, [2, 0]]
    boxes = np.concatenate([plain["boxes"].astype(np.float64), fb])
    labels = np.concatenate([plain["labels"], flipped["labels"]])
    scores = np.concatenate([plain["scores"], flipped["scores"]]).astype(np.float64)
    src = np.r_[np.zeros(len(plain["boxes"]), int), np.ones(len(fb), int)]
    overlap = np.nan_to_num(box_iou(torch.from_numpy(boxes), torch.from_numpy(boxes)).numpy())
    used = np.zeros(len(boxes), bool)
    keep_b, keep_l, keep_s = [], [], []
    for i in np.argsort(-scores, kind="stable"):
        if used[i]:
            continue
        used[i] = True
        b, s = boxes[i], scores[i]
        cand = np.nonzero(~used & (labels == labels[i]) & (src != src[i]))[0]
        if len(cand):
            k = cand[int(np.argmax(overlap[i, cand]))]
            if overlap[i, k] >= iou:
                used[k] = True
                b = (b * s + boxes[k] * scores[k]) / (s + scores[k])
        keep_b.append(b)
        keep_l.append(labels[i])
        keep_s.append(s)
    n = len(keep_b)
    return {"boxes": np.array(keep_b, np.float32).reshape(n, 4), "labels": np.array(keep_l, plain["labels"].dtype),
            "scores": np.array(keep_s, np.float32)}




