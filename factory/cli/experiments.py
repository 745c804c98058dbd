"""The experiment command: the paper's Table I (generators) and Table III (pose labelling), and
self-learning on a real capture (selflearn-real)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from factory.cli.common import (
    ARCHS,
    at_least,
    check_listen,
    console,
    free_port,
    local_worker_args,
    print_json,
    register_params,
    run_folder,
    security_opts,
    serve_locally,
    with_render_backend,
)
from factory.errors import FactoryError

DEFAULT_TABLE1_METHODS = "physics,uniform,physics_light,test_distribution"


def _serve(args: argparse.Namespace, listen: list[str], cfg, pipe, runs: Path, **coord_args) -> dict:  # type: ignore[no-untyped-def]
    """One run of the factory: a coordinator in this process, local and remote workers; its
    summary, or a FactoryError where a job failed."""
    from factory.coordinator import Coordinator

    worker_args = local_worker_args(args, pipe.kinds)  # before any job exists
    coord = Coordinator(cfg, runs, listen=listen, pipeline=pipe, zenoh_config=args.zenoh_config,
                        refusals_file=getattr(args, "refusals_file", None), **coord_args)
    summary = serve_locally(coord, args.workers, listen[0].replace("0.0.0.0", "127.0.0.1"), worker_args)
    if summary["failures"]:
        raise FactoryError(f"run {cfg.name}: {summary['failures']} jobs failed; see `factory inspect {runs / cfg.name}`")
    return summary


def _cmd_experiment(args: argparse.Namespace) -> int:
    from factory.experiments.table1 import BUDGETS, run_table1
    from factory.scene.load import load_config

    cfg = with_render_backend(load_config(args.config), args.backend)  # the training sets' render backend
    real = Path(args.real)
    if not (real.is_dir() and any(real.glob("shard-*.mcap"))):
        raise FactoryError(f"{real}: not an imported run; create one with `factory import bop ... --out {real}`")
    if args.name == "table3":
        return _cmd_table3(args, cfg, real)
    from dataclasses import replace

    budget = BUDGETS[args.budget].for_views(len(cfg.cameras))  # equal images whatever the rig (APC: 15 views)
    budget = replace(budget, scenes=args.scenes or budget.scenes, steps=args.steps or budget.steps)
    if args.workers == 0 and not args.listen:
        raise FactoryError("--workers 0 needs --listen ENDPOINT for workers on other machines to connect to")
    check_listen(args)  # an endpoint other hosts reach: TLS, credentials and ACL (or --insecure)
    listen = args.listen or [f"tcp/127.0.0.1:{free_port()}"]

    def generate(gcfg, pipe, data: Path) -> dict:  # type: ignore[no-untyped-def]
        """Each training set is a run of the factory: a coordinator, local and remote workers."""
        return _serve(args, listen, gcfg, pipe, data)

    if args.name == "selflearn-real":
        return _cmd_selflearn_real(args, cfg, real, budget, generate, listen)
    methods = tuple(m for m in args.methods.split(",") if m)
    report = run_table1(cfg, real, Path(args.out), budget, generate, score_threshold=args.score_threshold,
                        arch=args.arch, pretrained=args.pretrained, methods=methods, white_balance=args.white_balance,
                        reference_run=Path(args.reference) if args.reference else None, tta=args.tta,
                        evaluate_only=args.evaluate_only,
                        progress=lambda m: console.print(f"[bold]table1[/]: {m}"))
    console.print((Path(args.out) / "table1.md").read_text())
    print_json(report, rounded=False)
    return 0


def _cmd_selflearn_real(args: argparse.Namespace, cfg, real: Path, budget, generate, listen: list[str]) -> int:  # type: ignore[no-untyped-def]
    from factory.experiments.selflearn_real import run_selflearn_real
    from factory.store.reader import read_metadata

    params = register_params(argparse.Namespace(method="lcp-hypotheses", param=args.param, background=args.background))
    if args.background:
        T_bin = read_metadata(real).get("physim.run", {}).get("T_world_bin")
        if T_bin and "background_T_world" not in params:
            params["background_T_world"] = json.loads(T_bin)  # APC bin scans live in the bin's frame

    def label(lcfg, pipe, runs: Path) -> dict:  # type: ignore[no-untyped-def]
        """A fold's label run: register workers read the capture and the detector through the store API."""
        serve = {Path(pipe.spec.capture).name: Path(pipe.spec.capture), Path(pipe.spec.model_run).name: Path(pipe.spec.model_run)}
        return _serve(args, listen, lcfg, pipe, runs, serve_runs=serve)

    out = Path(args.out)
    report = run_selflearn_real(cfg, real, out, budget, generate, label, folds=args.folds, retrain_steps=args.retrain_steps, real_share=args.real_share,
                                params=params, score_threshold=args.score_threshold, arch=args.arch, pretrained=args.pretrained,
                                tta=args.tta, progress=lambda m: console.print(f"[bold]selflearn-real[/]: {m}"))
    console.print((out / "selflearn_real.md").read_text())
    print_json(report, rounded=False)
    return 0


def _cmd_table3(args: argparse.Namespace, cfg, real: Path) -> int:  # type: ignore[no-untyped-def]
    import numpy as np

    from factory.experiments.table3 import bop_symmetries, captures_from_run, detector_source, run_table3
    from factory.geometry.registration import METHODS, params_from_json

    captures = [c for c in captures_from_run(cfg, real) if any(np.frombuffer(v.depth_mm, "<u2").any() for v in c.views)]
    if not captures:
        raise FactoryError(f"{real}: no scene with depth and 6D ground-truth poses of {cfg.name}'s classes")
    methods = tuple(m for m in args.methods.split(",") if m) if args.methods != DEFAULT_TABLE1_METHODS else METHODS
    try:
        params = params_from_json(json.dumps(register_params(argparse.Namespace(method=methods[0], param=args.param,
                                                                                background=args.background))))
    except ValueError as exc:
        raise FactoryError(f"register params: {exc}") from exc
    detector = None
    if args.model:
        from factory.backends.detector.checkpoint import load_model

        model, classes, _ = load_model(run_folder(args.model))
        detector = detector_source(model, classes, params.score_threshold, params.consensus)
    sym = None
    if args.symmetries:
        from factory.experiments.importers import LM_NAMES

        sym = bop_symmetries(Path(args.symmetries), LM_NAMES)
    report = run_table3(captures, methods, params, Path(args.out), detector_boxes=detector, symmetries=sym, seeds=args.seeds,
                        progress=lambda m: console.print(f"[bold]table3[/]: {m}"))
    console.print((Path(args.out) / "table3.md").read_text())
    print_json(report["rows"], rounded=False)
    return 0


def add_parsers(sub) -> None:  # type: ignore[no-untyped-def]
    """Add the subparsers of experiment (table1, table3)."""
    xp = sub.add_parser("experiment", help="the paper's Table I (generators) or Table III (pose labelling) comparison, "
                                           "or self-learning on a real capture")
    xp.add_argument("name", choices=["table1", "table3", "selflearn-real"],
                    help="table1: generators compared; table3: segmentation source x registration; selflearn-real: synthetic "
                         "only vs + auto labels vs + ground-truth labels, cross-validated over the capture's views")
    xp.add_argument("--config", required=True, help="scene configuration whose classes match the real run (examples/lmo.toml)")
    xp.add_argument("--real", required=True, help="imported real run to evaluate on")
    xp.add_argument("--budget", default="smoke", choices=["smoke", "small", "cpu", "full"],
                    help="table1, selflearn-real: scenes and training steps per training set (smoke: minutes on a CPU)")
    xp.add_argument("--workers", type=at_least(0), default=2, help="local worker processes per factory run (training set, label run; 0: remote workers only)")
    xp.add_argument("--listen", action="append", default=None,
                    help="coordinator endpoint for workers on other machines (default: a loopback port)")
    xp.add_argument("--zenoh-config", help="zenoh JSON5 file of the training sets' coordinators (TLS, credentials, ACL)")
    security_opts(xp)
    xp.add_argument("--methods", default=DEFAULT_TABLE1_METHODS,
                    help="table1: generators; table3: registration methods (default: all four)")
    xp.add_argument("--model", help="table3: a training run whose detector gives the second segmentation source")
    xp.add_argument("--symmetries", help="table3: BOP models_info.json (errors modulo the objects' symmetries)")
    xp.add_argument("--seeds", type=at_least(1), default=1,
                    help="table3: each row run with this many seeds of the search (the register seed, seed + 1, ...): "
                         "its rates are their mean, each seed's success beside them")
    xp.add_argument("--param", action="append", default=[], help="table3, selflearn-real: register parameter KEY=VALUE")
    xp.add_argument("--background", default="", help="table3, selflearn-real: scan of the empty surface (PLY)")
    xp.add_argument("--folds", type=at_least(2), default=3,
                    help="selflearn-real: fold k holds out the views with view_index %% FOLDS == k (and labels the rest)")
    xp.add_argument("--retrain-steps", type=at_least(1),
                    help="selflearn-real: steps of the retrained detectors, from the synthetic one's weights (default: half of --steps)")
    xp.add_argument("--real-share", type=float, default=0.5,
                    help="selflearn-real: about this share of the retraining samples are the labelled real views, repeated (0: each once)")
    xp.add_argument("--arch", default=None, choices=list(ARCHS), help="table1, selflearn-real: the detectors' backbone (default: the budget's)")
    xp.add_argument("--pretrained", default="imagenet", choices=["imagenet", "none"], help="table1, selflearn-real: backbone weights")
    xp.add_argument("--score-threshold", type=float, default=0.5, help="detections scored below this are dropped")
    xp.add_argument("--backend", choices=["auto", "egl", "tiny", "cycles"], default=None,
                    help="table1, selflearn-real: the training sets' render backend instead of the configuration's "
                         "[render] backend (cycles: Blender Cycles draws the pixels; uniform cannot use it)")
    xp.add_argument("--white-balance", type=float, default=0.0, help="table1: white-balance augmentation probability")
    xp.add_argument("--tta", default="flip", choices=["none", "flip"],
                    help="table1, selflearn-real: test-time augmentation of the evaluation (flip: the mirrored image too, fused; default)")
    xp.add_argument("--evaluate-only", action="store_true",
                    help="table1: evaluate the detectors of a finished Table I in --out again (e.g. with another --tta); "
                         "its training sets, detectors and their times are kept")
    xp.add_argument("--reference", help="table1: a run whose 6D poses test_distribution aims at (default: --real's own; "
                                        "for a real run without poses, a `factory label` run of it)")
    xp.add_argument("--scenes", type=at_least(1), help="override the budget's scenes per training set")
    xp.add_argument("--steps", type=at_least(1), help="override the budget's training steps")
    xp.add_argument("--out", default="runs/experiment", help="folder of the training sets, detectors and the table")
    xp.set_defaults(func=_cmd_experiment)
