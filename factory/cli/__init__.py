"""The `factory` command line: the top parser and the entry point; the commands live in one module per group."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Iterator

from rich.markup import escape

from factory import __version__
from factory.cli import config, data, detector, experiments, label, run
from factory.cli.common import HelpFormatter, console, log_level
from factory.cli.run import DEFAULT_ENDPOINT
from factory.errors import FactoryError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="factory", description="physim factory: physics-aware synthetic data for perception",
                                formatter_class=HelpFormatter)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}", help="print the version and exit")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="log more on stderr: -v info (and the native libraries' own prints), -vv debug; "
                        "passed to the workers `up` starts")
    p.add_argument("-q", "--quiet", action="store_true", help="log only errors; results still go to stdout")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (run, data, detector, label, experiments, config):
        group.add_parsers(sub)
    for sp in parsers(p):  # every command's --help shows the defaults
        sp.formatter_class = HelpFormatter
    return p


def parsers(p: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """A parser and all its subcommands' parsers, nested ones too (`config check`)."""
    yield p
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                yield from parsers(sp)


def keep_stdout_for_results(level: int) -> None:
    """stdout carries only what the command prints as its result: file descriptor 1, which
    native libraries (pybullet's build time, EGL device choice, "Destroy EGL OpenGL window." at
    exit, open3d's warnings) and child processes write to, goes to stderr at -v, else nowhere;
    Python's `print` keeps the real stdout."""
    try:
        sys.stdout.flush()
        results = os.dup(1)
    except (OSError, ValueError):  # no stdout at all
        return
    native = os.open(os.devnull, os.O_WRONLY) if level > logging.INFO else os.dup(2)
    os.dup2(native, 1)
    os.close(native)
    sys.stdout = open(results, "w", buffering=1, encoding="utf-8", errors="replace")  # noqa: SIM115 - the process's stdout


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = log_level(args)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if argv is None:  # a process of its own (the console script, python -m factory.cli), not a call from a test
        keep_stdout_for_results(level)
    console.quiet = bool(args.quiet)
    if (getattr(args, "listen", "") is None and args.command not in ("label", "experiment")  # those pick a free port
            and not getattr(args, "connect", None)):  # a coordinator joining a router need not listen
        args.listen = [DEFAULT_ENDPOINT]
    try:
        return int(args.func(args))
    except FactoryError as exc:
        console.quiet = False  # -q keeps errors
        console.print("[red]error:[/]", escape(str(exc)), soft_wrap=True)  # a path in the message stays one piece to copy
        return 2
