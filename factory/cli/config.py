"""The config command: check a scene configuration, or show it with every default filled in."""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

from factory.cli.common import plural, print_json


def _cmd_check(args: argparse.Namespace) -> int:
    from factory.scene.load import load_config

    cfg = load_config(args.config)  # meshes too: what `factory up` checks before any job exists
    w, h = cfg.intrinsics.width, cfg.intrinsics.height
    classes = cfg.class_names
    facts = {"config": args.config, "ok": True, "name": cfg.name, "scenes": cfg.num_scenes, "objects": len(cfg.objects),
             "classes": classes, "cameras": len(cfg.cameras), "image": [w, h], "surface": cfg.surface.kind,
             "objects_per_scene": [cfg.scene.objects_min, cfg.scene.objects_max]}
    if args.json:
        print_json(facts)
    else:
        print(f"OK {args.config}: run {cfg.name}, {plural(cfg.num_scenes, 'scene')} of {cfg.scene.objects_min}-"
              f"{cfg.scene.objects_max} of {plural(len(cfg.objects), 'object')} ({plural(len(classes), 'class', 'classes')}: "
              f"{', '.join(classes)}) on a {cfg.surface.kind}, {plural(len(cfg.cameras), 'camera')} of {w}x{h}")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from factory.scene.fields import resolved, to_toml
    from factory.scene.load import load_config

    path = Path(args.config)
    load_config(path, validate_meshes=False)  # the same errors as every other command (invalid TOML among them)
    data = tomllib.loads(path.read_text())
    print(f"# {path.resolve()} with every default filled in (factory config show)")
    print(to_toml(resolved(data, path.resolve().parent, name=path.stem)), end="", flush=True)
    return 0


def add_parsers(sub) -> None:  # type: ignore[no-untyped-def]
    """Add the subparsers of config (check, show)."""
    cf = sub.add_parser("config", help="check a scene configuration, or show it with its defaults")
    cs = cf.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    ck = cs.add_parser("check", help="validate a configuration (meshes too): OK and what it makes, or the error (exit 2)")
    ck.add_argument("config", help="scene configuration (TOML)")
    ck.add_argument("--json", action="store_true", help="the summary as one JSON line instead")
    ck.set_defaults(func=_cmd_check)
    sh = cs.add_parser("show", help="the configuration with every default filled in and paths made absolute, as TOML")
    sh.add_argument("config", help="scene configuration (TOML)")
    sh.set_defaults(func=_cmd_show)
