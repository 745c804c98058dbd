"""Commands of the detector: train, evaluate."""

from __future__ import annotations

import argparse
from pathlib import Path

from factory.cli.common import ARCHS, at_least, console, print_json, progress_bar, sources


def _cmd_train(args: argparse.Namespace) -> int:
    from factory.backends.detector.engine import TrainConfig, train

    cfg = TrainConfig(arch=args.arch, pretrained=args.pretrained, steps=args.steps, batch=args.batch, lr=args.lr,
                      backbone_lr=args.backbone_lr, min_size=args.min_size, max_size=args.max_size, seed=args.seed,
                      checkpoint_every=args.checkpoint_every, backbone_weights=args.backbone_weights,
                      loader_workers=args.loader_workers, white_balance=args.white_balance)
    with progress_bar(args.steps, "train") as bar:
        task = bar.add_task("train", total=args.steps, extra="")

        def show(step: int, total: int, loss: float, terms: dict, ips: float) -> None:
            bar.update(task, completed=step, extra=f"loss {loss:.3f}  {ips:.1f} img/s")

        res = train(cfg, sources(args.data, args.connect, args.zenoh_config), Path(args.out), progress=show)
    console.print(f"[green]trained[/] {res['steps']} steps on {res['images']} images ({res['device']}, "
                  f"{res['images_per_s']:.2f} images/s); final loss {res['final_loss']:.3f}")
    print_json(res, rounded=False)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from factory.backends.detector.checkpoint import load_model
    from factory.backends.detector.evaluate import evaluate

    model, classes, _ = load_model(Path(args.model))
    (source,) = sources([args.on], args.connect, args.zenoh_config)
    report = evaluate(model, classes, source, score_threshold=args.score_threshold, out_dir=Path(args.out), tta=args.tta)
    console.print(f"success rate {report['success_rate']:.3f} (IoU > 0.5, score >= {args.score_threshold}), "
                  f"AP {report['AP']:.3f}, AP50 {report['AP50']:.3f} on {report['objects']} objects; "
                  f"{report['ms_per_image']:.0f} ms/image ({report['device']}); wrote {args.out}")
    print_json(report, rounded=False)

    return 0


def add_parsers(sub) -> None:  # type: ignore[no-untyped-def]
    """Add the subparsers of train, evaluate."""
    tr = sub.add_parser("train", help="train a Faster R-CNN on one or more runs")
    tr.add_argument("--data", action="append", required=True, help="run folder (or run name with --connect)")
    tr.add_argument("--connect", help="read the runs from a coordinator's store API instead")
    tr.add_argument("--zenoh-config", help="zenoh JSON5 config for --connect (TLS, credentials)")
    tr.add_argument("--out", required=True, help="training run folder (checkpoints are its MCAP attachments); resumes if it exists")
    tr.add_argument("--arch", default="efficientnet_lite0_fpn", choices=list(ARCHS), help="the detector's backbone")
    tr.add_argument("--pretrained", default="imagenet", choices=["imagenet", "none"],
                    help="imagenet: weights shipped in a PyPI wheel (efficientnet_lite0/1/2_fpn); none: from scratch")
    tr.add_argument("--steps", type=at_least(1), default=2000, help="optimiser steps")
    tr.add_argument("--batch", type=at_least(1), default=4, help="images per step")
    tr.add_argument("--lr", type=float, default=4e-4, help="heads (FPN, RPN, box head)")
    tr.add_argument("--backbone-lr", type=float, default=1e-4, help="the pretrained backbone body")
    tr.add_argument("--loader-workers", type=int, default=-1, help="DataLoader processes (-1: 0 on CPU, 4 on CUDA)")
    tr.add_argument("--min-size", type=int, default=480, help="images are resized so their shorter side is this many pixels ...")
    tr.add_argument("--max-size", type=int, default=640, help="... and their longer side at most this many")
    tr.add_argument("--seed", type=int, default=0, help="seed of the initialisation, sampling and augmentation")
    tr.add_argument("--checkpoint-every", type=at_least(1), default=200, help="steps between checkpoints (MCAP attachments)")
    tr.add_argument("--backbone-weights", help="local file of backbone weights (nothing is downloaded)")
    tr.add_argument("--white-balance", type=float, default=0.0,
                    help="probability of a per-channel colour gain (0.8-1.2) in augmentation")
    tr.set_defaults(func=_cmd_train)
    ev = sub.add_parser("evaluate", help="success rate and COCO AP of a detector on a run")
    ev.add_argument("--model", required=True, help="training run folder or checkpoint .pt")
    ev.add_argument("--on", required=True, help="run folder (or name with --connect)")
    ev.add_argument("--connect", help="read the run from a coordinator's store API at this endpoint instead")
    ev.add_argument("--zenoh-config", help="zenoh JSON5 config for --connect (TLS, credentials)")
    ev.add_argument("--score-threshold", type=float, default=0.5, help="detections scored below this are dropped")
    ev.add_argument("--out", default="eval", help="folder for report.json and detections.png")
    ev.add_argument("--tta", default="flip", choices=["none", "flip"],
                    help="test-time augmentation: flip also detects on the mirrored image and fuses the two (default)")
    ev.set_defaults(func=_cmd_evaluate)
