"""The `factory` command line."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from rich.console import Console

from factory.errors import FactoryError

console = Console(stderr=True)


def _cmd_preview(args: argparse.Namespace) -> int:
    from factory.config import load_config
    from factory.preview import preview

    cfg = load_config(args.config)
    with console.status(f"simulating and rendering scene {args.scene} of {cfg.name}"):
        info = preview(cfg, Path(args.out), args.scene)
    console.print(f"[green]wrote[/] {args.out}: {info['objects']} objects, {info['views']} views ({info['renderer']})")
    print(json.dumps(info))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="factory", description="physim factory: physics-aware synthetic data for perception")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)
    pv = sub.add_parser("preview", help="simulate and render one scene, write a contact sheet")
    pv.add_argument("--config", required=True)
    pv.add_argument("--out", default="preview.png")
    pv.add_argument("--scene", type=int, default=0)
    pv.set_defaults(func=_cmd_preview)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except FactoryError as exc:
        console.print(f"[red]error:[/] {exc}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
