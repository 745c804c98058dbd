"""The `factory` command line: the top parser and the entry point; the commands live in one module per group."""

from __future__ import annotations

import argparse
import logging

from rich.markup import escape

from factory.cli import data, detector, experiments, label, run
from factory.cli.common import console
from factory.errors import FactoryError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="factory", description="physim factory: physics-aware synthetic data for perception")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)
    for group in (data, run, detector, experiments, label):
        group.add_parsers(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if (getattr(args, "listen", "") is None and args.command not in ("label", "experiment")  # those pick a free port
            and not getattr(args, "connect", None)):  # a coordinator joining a router need not listen
        args.listen = ["tcp/127.0.0.1:7447"]
    try:
        return int(args.func(args))
    except FactoryError as exc:
        console.print("[red]error:[/]", escape(str(exc)), soft_wrap=True)  # a path in the message stays one piece to copy
        return 2
