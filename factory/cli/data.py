"""Commands on a run's data: preview, inspect, show, import, export."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from rich.markup import escape

from factory.cli.common import (
    at_least,
    console,
    plural,
    print_json,
    print_table,
    progress_bar,
    run_folder,
    warn_no_object,
    with_render_backend,
)
from factory.errors import FactoryError


def _cmd_preview(args: argparse.Namespace) -> int:
    from factory.experiments.preview import preview
    from factory.scene.load import load_config

    cfg = with_render_backend(load_config(args.config), args.backend)
    if args.scene >= cfg.num_scenes:
        raise FactoryError(f"--scene {args.scene}: {cfg.source} has {plural(cfg.num_scenes, 'scene')} "
                           f"(num_scenes = {cfg.num_scenes}): give 0 to {cfg.num_scenes - 1}")
    with console.status(f"simulating and rendering scene {args.scene} of {cfg.name}"):
        info = preview(cfg, Path(args.out), args.scene)
    if not info["labelled_objects"] and info["dropped"]:
        from collections import Counter

        warn_no_object(args.scene, dict(Counter(reason for _, reason in info["dropped"])))
    console.print(f"[green]wrote[/] {args.out}: {plural(info['objects'], 'object')}, {plural(info['views'], 'view')} ({info['renderer']})")
    print_json(info)
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from rich.table import Table

    from factory.store.dataset import summarize

    summ = summarize(run_folder(args.dir))
    t = Table(title=f"{summ['folder']}: {plural(len(summ['shards']), 'shard')}")
    t.add_column("channel")
    t.add_column("schema")
    t.add_column("messages", justify="right")
    for topic, info in summ["channels"].items():
        t.add_row(topic, info["schema"], str(info["messages"]))
    print_table(t)
    console.print(f"scenes settled {summ['scenes_settled']}, rendered {summ['scenes_rendered']}, images {summ['images']}, "
                  f"mean visible fraction {summ['mean_visib_fract']:.2f}, low-visibility labels {summ['low_visibility_labels']}")
    if summ["images_per_class"]:
        per_class = Table(title="images per class")
        for col in ("class", "images", "labels"):
            per_class.add_column(col, justify="left" if col == "class" else "right")
        for name, n in summ["images_per_class"].items():
            per_class.add_row(name, str(n), str(summ["instances_per_class"].get(name, 0)))
        print_table(per_class)
    st = summ["settle_steps"]
    if st["scenes"]:
        console.print(f"physics steps per scene: median {st['median']:.0f}, p90 {st['p90']:.0f}, max {st['max']}; "
                      f"{st['at_bound_unsettled']} of {st['scenes']} piles ended at the step bound unsettled; "
                      f"dropped objects {summ['dropped_objects'] or 'none'}")
    for scene, reasons in summ["empty_scenes"][:10]:
        warn_no_object(scene, reasons)
    for f in summ["failed_jobs"]:
        console.print(f"[red]failed[/] {f['job_id']} after {f['attempts']} attempts: {escape((f['error'] or '').strip())}")
    if args.json:
        print_json(summ)
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from factory.sheet import DrawBox, color_for, contact_sheet, draw_boxes, write_png
    from factory.store.dataset import read_views
    from factory.store.messages import decode_rgb

    views = read_views(run_folder(args.dir), args.scene)
    if not views:
        raise FactoryError(f"{args.dir}: no rendered views for scene {args.scene}")
    images, titles = [], []
    for (scene, v), view in sorted(views.items()):
        boxes = [DrawBox((o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2), o.class_name,
                         color_for(o.class_id), o.low_visibility) for o in view.labels.objects if o.px_count_visib > 0]
        images.append(draw_boxes(decode_rgb(view.rgb_png), boxes))
        titles.append(f"scene {scene} view {v}")
    write_png(args.out, contact_sheet(images, titles))
    console.print(f"[green]wrote[/] {args.out} ({plural(len(images), 'view')})")
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from factory.experiments.importers import import_apc, import_bop

    src = Path(args.dir)
    if not src.is_dir():
        raise FactoryError(f"{src}: no such folder (the {args.format.upper()} scene folder to import)")
    if args.frames is not None and (args.format != "bop" or args.frames < 1):
        raise FactoryError(f"--frames {args.frames}: " + ("a whole number of at least 1" if args.format == "bop"
                                                         else "bop scenes only (an APC scene is one scene of all its views)"))
    if args.format == "bop":
        scene_dir = src / "test" / args.scene if (src / "test" / args.scene).is_dir() else src / args.scene if args.scene else src
        if not (scene_dir / "scene_gt.json").is_file():
            raise FactoryError(f"{scene_dir}: not a BOP scene folder (no scene_gt.json); give the dataset root and --scene")
        rep = import_bop(scene_dir, Path(args.out), frames=args.frames)
    else:
        rep = import_apc(src, Path(args.out))
    console.print(f"[green]imported[/] {plural(rep.views, 'view')} of {plural(rep.scenes, 'scene')}, {plural(rep.objects, 'label')}, "
                  f"classes {', '.join(rep.class_names)} -> {rep.folder}")
    print_json({"folder": str(rep.folder), "scenes": rep.scenes, "views": rep.views, "objects": rep.objects,
                "class_names": rep.class_names})
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    if args.format == "coco":
        from factory.experiments.export import export_coco

        if args.segments:
            raise FactoryError("--segments: yolo only (COCO annotations carry RLE masks already)")
        res = export_coco(run_folder(args.run), Path(args.out))
        console.print(f"[green]exported[/] {plural(res['images'], 'image')}, {plural(res['annotations'], 'annotation')} -> {res['path']}")
        print_json(res)
        return 0
    return _export_streamed(args)


def _export_streamed(args: argparse.Namespace) -> int:
    """bop and yolo: written scene by scene, with a progress bar on stderr."""
    from factory.experiments.export_bop import export_bop
    from factory.experiments.export_yolo import export_yolo

    if args.segments and args.format != "yolo":
        raise FactoryError(f"--segments: yolo only (a {args.format.upper()} export writes its masks as PNGs)")
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", args.split):
        raise FactoryError(f"--split {args.split!r}: a folder name of letters, digits, '_', '-' and '.' (e.g. train, test)")
    from factory.experiments.export import refuse_non_empty

    run = run_folder(args.run)
    refuse_non_empty(Path(args.out))  # before a progress bar is drawn
    with progress_bar(0, f"export {args.format}") as bar:
        task = bar.add_task(args.format, total=None, extra="")

        def show(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total, extra=f"{plural(done, 'view')}")

        if args.format == "bop":
            res = export_bop(run, Path(args.out), split=args.split, progress=show)
        else:
            res = export_yolo(run, Path(args.out), split=args.split, segments=args.segments, progress=show)
    for note in res.get("notes", []):
        console.print(f"[yellow]note:[/] {escape(note)}")
    console.print(f"[green]exported[/] {plural(res['views'], 'view')} of {plural(res['scenes'], 'scene')}, "
                  f"{plural(res['objects'], 'object')} -> {res['out']} ({res['views_per_s']:.0f} views/s)")
    print_json(res)
    return 0


def add_parsers(sub) -> None:  # type: ignore[no-untyped-def]
    """Add the subparsers of preview, inspect, import, export, show."""
    pv = sub.add_parser("preview", help="simulate and render one scene, write a contact sheet")
    pv.add_argument("--config", required=True, help="scene configuration (TOML)")
    pv.add_argument("--out", default="preview.png", help="the contact sheet (PNG) to write")
    pv.add_argument("--scene", type=at_least(0), default=0, help="which scene of the run to simulate (its seed comes from the index)")
    pv.add_argument("--backend", choices=["auto", "egl", "tiny", "cycles"], default=None,
                    help="the render backend instead of the configuration's [render] backend; cycles: each view's Cycles image "
                         "beside its EGL twin")
    pv.set_defaults(func=_cmd_preview)
    ins = sub.add_parser("inspect", help="channels, counts, classes, label statistics, failures of a run")
    ins.add_argument("dir", help="a run folder, or a folder holding exactly one run")
    ins.add_argument("--json", action="store_true", help="then the summary as one JSON line")
    ins.set_defaults(func=_cmd_inspect)
    im = sub.add_parser("import", help="real data into the MCAP layout (source=real)")
    im.add_argument("format", choices=["bop", "apc"], help="bop: a BOP dataset scene; apc: an APC Shelf&Tote scene folder")
    im.add_argument("dir", help="the BOP dataset root (with --scene) or scene folder, or the APC scene folder")
    im.add_argument("--scene", default="", help="BOP scene id, e.g. 000002")
    im.add_argument("--out", required=True, help="run folder to create")
    im.add_argument("--frames", type=int, default=None, help="bop: only the first N frames of the scene")
    im.set_defaults(func=_cmd_import)
    ex = sub.add_parser("export", help="a run as another dataset format (COCO, BOP, YOLO)")
    ex.add_argument("format", choices=["coco", "bop", "yolo"],
                    help="coco: a COCO detection dataset (annotations JSON and images); bop: the BOP 6D pose format "
                         "(scene_gt*.json, scene_camera.json, rgb/, depth/, masks, models in mm); yolo: Ultralytics "
                         "(images/, labels/*.txt, data.yaml)")
    ex.add_argument("run", help="the run folder to export")
    ex.add_argument("out", help="the folder to write the dataset to (bop, yolo: a new or empty folder)")
    ex.add_argument("--split", default="train", help="bop, yolo: the split folder to write (e.g. train, val, test)")
    ex.add_argument("--segments", action="store_true", help="yolo: polygons of the visible masks instead of boxes")
    ex.set_defaults(func=_cmd_export)
    sh = sub.add_parser("show", help="one scene's views with boxes drawn, as a PNG")
    sh.add_argument("dir", help="a run folder, or a folder holding exactly one run")
    sh.add_argument("--scene", type=int, default=0, help="the scene index")
    sh.add_argument("--out", default="sheet.png", help="the contact sheet (PNG) to write")
    sh.set_defaults(func=_cmd_show)
