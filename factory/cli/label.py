"""The label command: pose-estimation labels of a capture run, through a coordinator."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from factory.cli.common import (
    REGISTER_METHODS,
    at_least,
    check_listen,
    console,
    free_port,
    local_worker_args,
    print_json,
    print_table,
    register_params,
    run_folder,
    security_opts,
    serve_locally,
)
from factory.errors import FactoryError


def _cmd_label(args: argparse.Namespace) -> int:
    from factory.coordinator import Coordinator
    from factory.pipelines.label import LabelPipeline, LabelSpec, label_config, label_report, label_sheet_png
    from factory.scene.load import load_config
    from factory.store.reader import read_metadata

    capture = run_folder(args.on)
    out = Path(args.out)
    if out.resolve() == capture.resolve():
        raise FactoryError(f"--out {out} is the capture itself; choose another folder")
    boxes, _, model = args.boxes.partition(":")
    model_run = run_folder(model) if model else None
    params = register_params(args)
    if args.background:
        T_bin = read_metadata(capture).get("physim.run", {}).get("T_world_bin")
        if T_bin and "background_T_world" not in params:
            params["background_T_world"] = json.loads(T_bin)  # APC bin scans live in the bin's frame
    cfg = label_config(load_config(args.config), capture, out.name)
    pipe = LabelPipeline(cfg, LabelSpec(capture, boxes, model_run, params))
    serve = {capture.name: capture, **({model_run.name: model_run} if model_run else {})}
    # local register workers read the capture through the store API: a user with the reader role too
    worker_args = [] if args.connect else local_worker_args(args, pipe.kinds)
    check_listen(args)  # an endpoint other hosts reach: TLS, credentials and ACL (or --insecure), before anything is made
    if args.connect:  # a peer of an existing router: its workers (on any host) serve the jobs
        coord = Coordinator(cfg, out.parent, listen=args.listen or [], mode="peer", connect=[args.connect], pipeline=pipe,
                            serve_runs=serve, lease_s=args.lease_s, zenoh_config=args.zenoh_config)
        summary = serve_locally(coord, args.workers, args.connect)
    else:
        listen = args.listen or [f"tcp/127.0.0.1:{free_port()}"]
        coord = Coordinator(cfg, out.parent, listen=listen, pipeline=pipe, serve_runs=serve, lease_s=args.lease_s,
                            zenoh_config=args.zenoh_config, refusals_file=getattr(args, "refusals_file", None))
        summary = serve_locally(coord, args.workers, listen[0].replace("0.0.0.0", "127.0.0.1"), worker_args)
    report = label_report(capture, out, cfg.class_names)
    (out / "label_report.json").write_text(json.dumps(report, indent=2))
    sheet = label_sheet_png(capture, out, out / "labels.png")
    from rich.table import Table

    t = Table(title=f"{out.name}: {boxes} boxes, {args.method}")
    for col in ("scene", "object", "verdict", "lcp", "rmse mm", "in box", "depth viol.", "surface", "views", "points", "s"):
        t.add_column(col)
    for o in report["objects"]:
        t.add_row(str(o["scene"]), o["class"], "[green]accepted[/]" if o["accepted"] else f"[red]{o['reason']}[/]", f"{o['lcp']:.2f}",
                  f"{o['rmse_mm']:.1f}", f"{o['box_agreement']:.2f}", f"{o['depth_violation']:.2f}", f"{o['surface_agreement']:.2f}", str(o["views_with_box"]),
                  str(o["cloud_points"]), f"{o['seconds']:.2f}")
    print_table(t)
    if report["pairs"]:
        console.print(f"projected visible boxes vs the capture's boxes: IoU > 0.5 in {report['iou_over_0.5']}/{report['pairs']} "
                      f"(object, view) pairs ({report['share']:.0%}); {report['false_labels']} labels of objects the capture does not show")
    console.print(f"wrote {out} and {sheet}")
    print_json({"summary": summary, **{k: v for k, v in report.items() if k != "pair_ious"}}, rounded=False)
    return 0 if summary["failures"] == 0 else 1


def add_parsers(sub) -> None:  # type: ignore[no-untyped-def]
    """Add the subparsers of label."""
    lb = sub.add_parser("label", help="label a capture run by pose estimation (register jobs through a coordinator)")
    lb.add_argument("--on", required=True, help="capture run folder (factory import apc|bop, or a reality run)")
    lb.add_argument("--config", required=True, help="configuration naming the object models and the resting surface")
    lb.add_argument("--boxes", default="gt", help="gt (the capture's visible boxes) or model:TRAIN_RUN (a trained detector)")
    lb.add_argument("--method", default="lcp-hypotheses", choices=REGISTER_METHODS, help="registration method")
    lb.add_argument("--out", required=True, help="the labelled run's folder")
    lb.add_argument("--background", default="", help="scan of the empty surface (PLY), e.g. ../shared/data/apc/bins/binB.ply")
    lb.add_argument("--param", action="append", default=[], help="register parameter KEY=VALUE (voxel_m, min_lcp, crop, ...)")
    lb.add_argument("--workers", type=at_least(0), default=1, help="local register workers (0: remote workers only, with --listen)")
    lb.add_argument("--listen", action="append", default=None, help="coordinator endpoint (default: a loopback port)")
    lb.add_argument("--lease-s", type=float, default=30.0, help="a job whose lease is not renewed for this long is requeued")
    lb.add_argument("--connect", help="join the zenoh router at this endpoint (workers connected to it do the jobs)")
    lb.add_argument("--zenoh-config", help="zenoh JSON5 config (TLS, credentials)")
    security_opts(lb)
    lb.set_defaults(func=_cmd_label)
