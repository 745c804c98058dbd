"""The README's command list, made from the parser itself so it never misses a flag:
`python -m factory.cli.reference` prints it, `--write` puts it in README.md between its markers
(tests/unit/test_cli_reference.py fails when they differ)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path

BEGIN = "<!-- cli reference: generated from the parser by `python -m factory.cli.reference --write` -->"
END = "<!-- end of cli reference -->"
README = Path(__file__).resolve().parents[2] / "README.md"


def _subparsers(p: argparse.ArgumentParser) -> Iterator[tuple[str, str, argparse.ArgumentParser]]:
    """(name, help, parser) of each command, nested groups (`config check`) as their own commands."""
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            for name, sp in action.choices.items():
                if any(isinstance(a, argparse._SubParsersAction) for a in sp._actions):
                    for sub, text, ssp in _subparsers(sp):
                        yield f"{name} {sub}", text, ssp
                else:
                    yield name, helps.get(name, ""), sp


def _md(text: str) -> str:
    return text.replace("|", "\\|")


def _usage(a: argparse.Action, *, short: bool = False) -> str:
    """How one argument is written: `DIR`, `bop|apc`, `--out OUT`, `--json`; `short`: an
    option's value only where it is a choice or has a metavar of its own (`--tta none|flip`)."""
    value = "|".join(map(str, a.choices)) if a.choices else (a.metavar if isinstance(a.metavar, str) else a.dest.upper())
    if not a.option_strings:
        return value
    flag = max(a.option_strings, key=len)
    if a.nargs == 0 or (short and not a.choices and not isinstance(a.metavar, str)):
        return flag
    return f"{flag} {value}"


def cli_table(parser: argparse.ArgumentParser) -> str:
    """One row per command: what is always written (positionals, required options), what it
    does, and its other options."""
    rows = ["| command | what it does | options |", "|---|---|---|"]
    top = [_usage(a) for a in parser._actions if a.option_strings and not isinstance(a, argparse._HelpAction)]
    rows.append(f"| `factory` | {_md(parser.description or '')} | {' '.join(f'`{_md(u)}`' for u in top)} |")
    for name, text, sp in _subparsers(parser):
        args = [a for a in sp._actions if not isinstance(a, argparse._HelpAction) and a.help != argparse.SUPPRESS]
        always = [_usage(a) for a in args if not a.option_strings or a.required]
        other = [_usage(a, short=True) for a in args if a.option_strings and not a.required]
        rows.append(f"| `{_md(' '.join(['factory', name, *always]))}` | {_md(text)} | "
                    f"{' '.join(f'`{_md(u)}`' for u in other)} |")
    return "\n".join(rows) + "\n"


def readme_block(text: str) -> str:
    """The generated part of a README's text (between the markers)."""
    if BEGIN not in text or END not in text:
        raise ValueError(f"README has no {BEGIN!r} ... {END!r} block")
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip("\n") + "\n"


def with_block(text: str, block: str) -> str:
    head, rest = text.split(BEGIN, 1)
    return f"{head}{BEGIN}\n{block}{END}{rest.split(END, 1)[1]}"


def main(argv: list[str] | None = None) -> int:
    from factory.cli import build_parser

    ap = argparse.ArgumentParser(prog="python -m factory.cli.reference", description=__doc__)
    ap.add_argument("--write", action="store_true", help=f"write the table into {README.name} between its markers")
    args = ap.parse_args(argv)
    table = cli_table(build_parser())
    if args.write:
        README.write_text(with_block(README.read_text(), table))
        print(f"wrote the command list into {README}", file=sys.stderr)
    else:
        sys.stdout.write(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
