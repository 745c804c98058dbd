"""The reference users read is the code's own: every option has help and shows its default, the
README's command list and docs/config_reference.md are generated and current, the documented
configuration fields are the loader's, and `config show` writes a configuration that loads
back to the same one. Also the small output helpers (rounding, plurals, what differs in a
configuration)."""

from __future__ import annotations

import argparse
import json
import math
import re
import tomllib
from pathlib import Path

import pytest

from factory import __version__
from factory.cli import build_parser, parsers
from factory.cli.common import REGISTER_METHODS, plural, tidy
from factory.cli.reference import README, cli_table, readme_block
from factory.coordinator.recovery import config_differences
from factory.errors import ConfigError
from factory.scene import fields
from factory.scene.load import load_config, parse_config

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared" / "data"


def _commands(p: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    return [(sp.prog, sp) for sp in parsers(p)]


def test_every_argument_of_every_command_has_help():
    missing = [f"{prog} {a.option_strings or a.dest}" for prog, sp in _commands(build_parser()) for a in sp._actions
               if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)) and not (a.help or "").strip()]
    assert not missing, f"arguments without help: {missing}"
    for action in (a for _, sp in _commands(build_parser()) for a in sp._actions if isinstance(a, argparse._SubParsersAction)):
        assert all((c.help or "").strip() for c in action._choices_actions), [c.dest for c in action._choices_actions if not c.help]


def test_help_shows_defaults_worth_showing():
    p = build_parser()
    up = next(sp for prog, sp in _commands(p) if prog == "factory up")
    text = " ".join(up.format_help().split())
    assert "(default: 2)" in text  # --workers
    assert "(default: runs)" in text  # --out
    assert "(default: None)" not in text and "(default: False)" not in text


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"factory {__version__}"


def test_method_takes_only_registration_methods(capsys):
    from factory.geometry.registration import METHODS

    assert REGISTER_METHODS == METHODS
    assert build_parser().parse_args(["up", "--method", "fgr-icp"]).method == "fgr-icp"
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["up", "--method", "nonsense"])
    assert exc.value.code == 2
    assert "invalid choice: 'nonsense'" in capsys.readouterr().err


def test_verbosity_flags():
    from factory.cli.common import log_level

    p = build_parser()
    assert log_level(p.parse_args(["status"])) == 30
    assert log_level(p.parse_args(["-v", "status"])) == 20
    assert log_level(p.parse_args(["-vv", "status"])) == 10
    assert log_level(p.parse_args(["-q", "status"])) == 40


def test_readme_command_list_is_the_parsers():
    """Regenerate with `python -m factory.cli.reference --write`."""
    table = cli_table(build_parser())
    assert readme_block(README.read_text()) == table, "README's command list is stale: python -m factory.cli.reference --write"
    for flag in ("--exit-when-done", "--handler", "reconfigure", "--keep-serving", "--version", "--quiet"):
        assert flag in table
    assert len(README.read_text().splitlines()) <= 250


def test_config_reference_is_current():
    """Regenerate with `python -m factory.scene.fields --write`."""
    assert fields.DOC.read_text() == fields.markdown(), "docs/config_reference.md is stale: python -m factory.scene.fields --write"


BASE = {
    "objects": [{"builtin": "duck"}],
    "camera": {"fx": 300.0, "fy": 300.0, "cx": 159.5, "cy": 119.5, "width": 320, "height": 240},
    "cameras": {"look_at": [{"eye": [0.5, 0.0, 0.5], "target": [0, 0, 0]}]},
}


def _known_fields(table: str) -> set[str]:
    """The fields the loader accepts in one table, from its answer to an unknown one."""
    data = json.loads(json.dumps(BASE))
    head, _, key = table.rpartition(".")
    if table == "":
        data["zz_unknown"] = 1
    elif table == "objects":
        data["objects"][0]["zz_unknown"] = 1
    else:
        (data.setdefault(head, {}) if head else data).setdefault(key, {})["zz_unknown"] = 1
    with pytest.raises(ConfigError) as exc:
        parse_config(data)
    text = str(exc.value)
    assert "zz_unknown" in text and "known fields here: " in text, text
    return set(re.split(r",\s*", text.split("known fields here: ", 1)[1].strip()))


@pytest.mark.parametrize("table", [t.name for t in fields.TABLES if t.name != "cameras.look_at"])
def test_documented_fields_are_the_loaders(table: str):
    documented = {f.key for f in fields.table(table).fields}
    if table == "":
        documented |= {t.name for t in fields.TABLES if t.name and "." not in t.name}
    elif table == "cameras":
        documented |= {"shell"}
    assert documented == _known_fields(table)


def test_every_field_has_type_and_meaning():
    for t in fields.TABLES:
        for f in t.fields:
            assert f.type and f.meaning, f"{t.header} {f.key}"
    by_key = {f.key: f for f in fields.table("physics").fields}
    assert by_key["linear_tol_m_s"].shown_unit == "m/s" and by_key["timestep_hz"].shown_unit == "Hz"


def _same(a, b) -> None:  # type: ignore[no-untyped-def]
    da, db = json.loads(a.to_json()), json.loads(b.to_json())
    da.pop("source"), db.pop("source")
    assert da == db


def _round_trip(path: Path, tmp_path: Path) -> None:
    text = fields.to_toml(fields.resolved(tomllib.loads(path.read_text()), path.resolve().parent, name=path.stem))
    out = tmp_path / f"shown-{path.name}"  # another file name: the run's name is written out
    out.write_text(text)
    _same(load_config(path, validate_meshes=False), load_config(out, validate_meshes=False))


def test_show_round_trips_a_minimal_configuration(tmp_path):
    """Every default `config show` fills in is the loader's (a wrong one would change the spec)."""
    src = tmp_path / "src" / "minimal.toml"
    src.parent.mkdir()
    data = {**BASE, "cameras": {**BASE["cameras"], "shell": {"count": 2}}, "distractors": {"count": [1, 2]},
            "reality": {}, "lighting": {}, "render": {}, "physics": {}, "scene": {}, "surface": {}}
    src.write_text(fields.to_toml(data))
    _round_trip(src, tmp_path)
    shown = tomllib.loads(fields.to_toml(fields.resolved(data, src.parent)))
    assert shown["physics"]["timestep_hz"] == 240.0 and shown["surface"]["wall_m"] == 0.01
    assert shown["cameras"]["shell"]["radius_m"] == [0.5, 1.0] and shown["distractors"]["shapes"] == 24
    assert "objects_from" not in shown  # optional tables stay absent


@pytest.mark.parametrize("name", ["tabletop", "lmo", "apc_shelf"])
def test_show_round_trips_the_examples(tmp_path, name: str):
    if name != "tabletop" and not SHARED.is_dir():
        pytest.skip("needs ../shared/data")
    _round_trip(ROOT / "examples" / f"{name}.toml", tmp_path)


def test_tidy_rounds_for_people_and_strict_json():
    assert tidy({"p90": 362.40000000000003, "x": [0.000123456, 2.0, 7], "n": math.nan}) == {"p90": 362.4, "x": [0.000123, 2.0, 7], "n": None}
    assert tidy(1.23456789e9) == 1234567890.0 and tidy(0.0) == 0.0 and tidy(True) is True


def test_plural():
    assert [plural(1, "scene"), plural(2, "scene"), plural(0, "class", "classes")] == ["1 scene", "2 scenes", "0 classes"]


def test_config_differences_name_the_field():
    run = {"num_scenes": 8, "scene": {"objects_min": 3}, "objects": [{"name": "duck"}, {"name": "mug"}]}
    asked = {"num_scenes": 4, "scene": {"objects_min": 3}, "objects": [{"name": "duck"}, {"name": "cup"}]}
    assert config_differences(run, asked) == ['num_scenes: the run has 8, this command asks 4',
                                              'objects[1].name: the run has "mug", this command asks "cup"']
    assert len(config_differences({f"k{i}": i for i in range(9)}, {f"k{i}": -i - 1 for i in range(9)})) == 3
    # a field only one side has is named as such (it once made an empty list: "different configuration: ;")
    assert config_differences({"reality": {}}, {"reality": {"world_seed": 7}}) == \
        ['reality.world_seed: the run has no such field, this command asks 7']


def test_a_run_started_before_a_null_default_field_existed_continues(tmp_path):
    """A run folder whose stored configuration lacks a field added since, whose default is null,
    continues; a real difference is still refused, by its field."""
    from factory.coordinator.recovery import check_same_config
    from factory.pipelines.generate import make_pipeline
    from factory.queue.jobs import JobTable
    from factory.scene.load import load_config

    cfg = load_config(ROOT / "examples" / "tabletop.toml")
    _, pipe = make_pipeline(cfg, "physics")
    old = json.loads(pipe.config_json)
    assert old["reality"]["world_seed"] is None
    del old["reality"]["world_seed"]
    table = JobTable(tmp_path / "jobs.sqlite")
    check_same_config(table, pipe, tmp_path)  # stores this command's settings
    table.set_meta("config_json", json.dumps(old))
    check_same_config(table, pipe, tmp_path)  # the older run's configuration continues
    old["num_scenes"] = cfg.num_scenes + 1
    table.set_meta("config_json", json.dumps(old))
    with pytest.raises(ConfigError, match=f"num_scenes: the run has {cfg.num_scenes + 1}"):
        check_same_config(table, pipe, tmp_path)


def _command(p: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


@pytest.mark.parametrize("command", ["up", "coordinator", "status", "cancel"])
def test_the_folder_of_runs_is_named_apart_from_what_a_command_writes(command: str) -> None:
    """--runs is the folder that holds runs; --out is what a command writes itself. The commands
    that take a folder of runs still accept --out for it, unlisted."""
    extra = ["--run", "r"] if command == "cancel" else []
    p = build_parser()
    assert p.parse_args([command, *extra]).out == "runs"
    assert p.parse_args([command, *extra, "--runs", "a"]).out == "a"
    assert p.parse_args([command, *extra, "--out", "b"]).out == "b"
    text = _command(p, command).format_help()
    assert "--runs DIR" in text and "--out" not in text
    for writer in ("label", "train", "preview", "evaluate", "experiment"):
        assert "--out" in _command(p, writer).format_help() and "--runs" not in _command(p, writer).format_help()
