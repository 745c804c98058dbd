"""Train a Faster R-CNN on runs; checkpoints are MCAP attachments of a training run; evaluate."""

from __future__ import annotations

import io
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from factory.errors import ConfigError, Fatal
from factory.evaluation import Detection, GroundTruth, coco_ap, match, success_rate
from factory.store.reader import shards
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm
from workers.train.data import Augment, RunSource, Sample, augment, to_samples, to_tensor
from workers.train.model import build_detector, device


@dataclass(frozen=True)
class TrainConfig:
    arch: str = "mobilenet_v3_large_fpn"
    steps: int = 200
    batch: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 20
    clip_norm: float = 10.0
    min_size: int = 480
    max_size: int = 640
    seed: int = 0
    checkpoint_every: int = 100
    log_every: int = 10
    augment: bool = True
    min_visib_fract: float = 0.1
    backbone_weights: str | None = None


Progress = Callable[[int, int, float, dict[str, float], float], None]


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up, then cosine decay to 5% of the base rate."""
    if step < warmup:
        return (step + 1) / warmup
    t = (step - warmup) / max(1, total - warmup)
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))


def _checkpoint_bytes(obj: dict[str, Any]) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def latest_checkpoint(folder: Path) -> dict[str, Any] | None:
    """The newest checkpoint attachment of a training run (None if there is none)."""
    from mcap.reader import NonSeekingReader

    best: tuple[int, bytes] | None = None
    for path in shards(folder):
        with open(path, "rb") as f:
            try:
                for att in NonSeekingReader(f, record_size_limit=None).iter_attachments():
                    if att.name.startswith("checkpoint-") and att.name.endswith(".pt"):
                        step = int(att.name[len("checkpoint-"):-3])
                        if best is None or step >= best[0]:
                            best = (step, att.data)
            except Exception:  # noqa: BLE001 - truncated tail
                continue
    if best is None:
        return None
    return torch.load(io.BytesIO(best[1]), map_location="cpu", weights_only=False)


def load_model(path: Path) -> tuple[torch.nn.Module, list[str], dict[str, Any]]:
    """A model from a training run folder (its latest checkpoint) or a .pt file."""
    path = Path(path)
    ckpt = latest_checkpoint(path) if path.is_dir() else torch.load(path, map_location="cpu", weights_only=False)
    if ckpt is None:
        raise ConfigError(str(path), "--model", "no checkpoint found (a training run folder or a .pt file)")
    args = ckpt["args"]
    model = build_detector(args["arch"], len(ckpt["classes"]) + 1, min_size=args["min_size"], max_size=args["max_size"])
    model.load_state_dict(ckpt["model"])
    return model.eval(), list(ckpt["classes"]), ckpt


def train(cfg: TrainConfig, sources: list[RunSource], out: Path, *, progress: Progress | None = None) -> dict[str, Any]:
    classes: list[str] = []
    for s in sources:
        classes += [c for c in s.class_names() if c not in classes]
    samples: list[Sample] = [x for s in sources for x in to_samples(s, classes, min_visib_fract=cfg.min_visib_fract)]
    if not samples:
        raise Fatal("no training images in " + ", ".join(s.name for s in sources))
    dev = device()
    torch.manual_seed(cfg.seed)
    model = build_detector(cfg.arch, len(classes) + 1, min_size=cfg.min_size, max_size=cfg.max_size,
                           backbone_weights=cfg.backbone_weights).to(dev)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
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
    writer = ShardWriter(out, metadata={"physim.train": {"args": json.dumps(asdict(cfg)), "classes": json.dumps(classes),
                                                          "data": json.dumps([s.name for s in sources]), "device": str(dev)}})
    aug = Augment()
    history: list[dict[str, float]] = []
    model.train()
    t0, last_loss = time.perf_counter(), float("nan")
    try:
        for step in range(start, cfg.steps):
            rng = np.random.default_rng([cfg.seed, step])
            batch = [samples[i] for i in rng.integers(0, len(samples), cfg.batch)]
            images, targets = [], []
            for s in batch:
                img, boxes = augment(s, rng, aug) if cfg.augment else (s.image, s.boxes)
                images.append(to_tensor(img).to(dev))
                targets.append({"boxes": torch.from_numpy(boxes).float().reshape(-1, 4).to(dev),
                                "labels": torch.from_numpy(s.labels).to(dev)})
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
                msg = pbm.TrainMetrics(step=done, loss=last_loss, lr=float(sched.get_last_lr()[0]), images_per_s=ips, eta_s=eta)
                msg.terms.update(terms)
                writer.write("/train/metrics", msg, done * 1_000_000)
                history.append({"step": done, "loss": last_loss})
            if progress:
                progress(done, cfg.steps, last_loss, terms, ips)
            if done % cfg.checkpoint_every == 0 or done == cfg.steps:
                ckpt = {"model": model.state_dict(), "optimizer": opt.state_dict(), "lr_scheduler": sched.state_dict(),
                        "args": asdict(cfg), "step": done, "classes": classes, "loss": last_loss,
                        "torch_rng": torch.get_rng_state()}
                writer.attach(f"checkpoint-{done:07d}.pt", "application/x-pytorch", _checkpoint_bytes(ckpt))
                writer.commit()
    finally:
        writer.finish()
    return {"classes": classes, "images": len(samples), "start_step": start, "steps": cfg.steps, "final_loss": last_loss,
            "history": history, "seconds": round(time.perf_counter() - t0, 1), "device": str(dev)}


@torch.inference_mode()
def predict(model: torch.nn.Module, images: list[np.ndarray], batch: int = 4) -> list[dict[str, np.ndarray]]:
    dev = next(model.parameters()).device
    model.eval()
    out = []
    for i in range(0, len(images), batch):
        for r in model([to_tensor(im).to(dev) for im in images[i:i + batch]]):
            out.append({k: v.cpu().numpy() for k, v in r.items()})
    return out


def evaluate(model: torch.nn.Module, classes: list[str], source: RunSource, *, score_threshold: float = 0.5,
             min_visib_fract: float = 0.1, out_dir: Path | None = None, sample_images: int = 8) -> dict[str, Any]:
    """The paper's success rate and COCO AP on a run; a JSON report and a PNG of detections."""
    eval_classes = source.class_names()
    common = [c for c in eval_classes if c in classes]
    samples = to_samples(source, common, min_visib_fract=min_visib_fract)
    preds = predict(model, [s.image for s in samples])
    gts, dets, sizes = [], [], {}
    for i, (s, p) in enumerate(zip(samples, preds)):
        sizes[i] = (s.image.shape[1], s.image.shape[0])
        gts += [GroundTruth(i, int(c), tuple(map(float, b))) for b, c in zip(s.boxes, s.labels)]
        for b, lab, sc in zip(p["boxes"], p["labels"], p["scores"]):
            name = classes[int(lab) - 1]
            if name in common:
                dets.append(Detection(i, common.index(name) + 1, tuple(map(float, b)), float(sc)))
    succ = success_rate(gts, dets, score_threshold=score_threshold)
    ap = coco_ap(gts, dets, list(range(1, len(common) + 1)), sizes)
    report = {
        "run": source.name, "images": len(samples), "objects": len(gts), "score_threshold": score_threshold,
        "success_rate": succ["success_rate"], "AP": ap["AP"], "AP50": ap["AP50"],
        "per_class": {c: {"success_rate": succ["per_class"].get(k + 1, 0.0), **ap["per_class"].get(k + 1, {})}
                      for k, c in enumerate(common)},
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "report.json").write_text(json.dumps(report, indent=2))
        _detections_png(samples, gts, dets, common, score_threshold, out_dir / "detections.png", sample_images)
        report["files"] = [str(out_dir / "report.json"), str(out_dir / "detections.png")]
    return report


def _detections_png(samples: list[Sample], gts: list[GroundTruth], dets: list[Detection], classes: list[str],
                    thr: float, path: Path, n: int) -> None:
    from factory.sheet import DrawBox, contact_sheet, draw_boxes, write_png

    m = match(gts, dets, score_threshold=thr)
    hits = {id(g) for g in m.hits}
    images, titles = [], []
    for i, s in enumerate(samples[:n]):
        boxes = [DrawBox(g.box, classes[g.class_id - 1], (40, 200, 40) if id(g) in hits else (220, 40, 40))
                 for g in gts if g.image_id == i]
        boxes += [DrawBox(d.box, f"{classes[d.class_id - 1]} {d.score:.2f}", (240, 210, 30), dashed=True)
                  for d in m.false_positives if d.image_id == i]
        images.append(draw_boxes(s.image, boxes))
        titles.append(f"{s.key[0]} scene {s.key[1]} view {s.key[2]}")
    if images:
        write_png(path, contact_sheet(images, titles, columns=4))
