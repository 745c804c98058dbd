"""Counts on the command line are checked by argparse before anything starts: a zero or negative
number of scenes, workers, steps or rounds is refused naming the flag, exit 2, nothing written."""

from __future__ import annotations

import pytest
from conftest import ROOT
from factory_helpers import factory


@pytest.mark.parametrize(("args", "flag"), [
    (("up", "--scenes", "0"), "--scenes"),
    (("up", "--scenes", "-1"), "--scenes"),
    (("up", "--workers", "0"), "--workers"),
    (("up", "--workers", "-1"), "--workers"),
    (("up", "--workers", "two"), "--workers"),
    (("up", "--rounds", "0"), "--rounds"),
    (("experiment", "table1", "--scenes", "0"), "--scenes"),
    (("experiment", "table1", "--steps", "0"), "--steps"),
])
def test_counts_below_their_least_are_refused_by_flag(tmp_path, args: tuple[str, ...], flag: str) -> None:
    out = tmp_path / "runs"
    proc = factory(*args, "--config", str(ROOT / "examples" / "tabletop.toml"), "--out", str(out), check=False, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"argument {flag}: must be a whole number of at least" in " ".join(proc.stderr.split()), proc.stderr
    assert "tabletop.toml" not in proc.stderr  # the flag is blamed, not the file
    assert not out.exists()


def test_no_local_workers_says_how_to_start_remote_ones(tmp_path) -> None:
    proc = factory("up", "--workers", "0", "--config", str(ROOT / "examples" / "tabletop.toml"), "--runs", str(tmp_path / "runs"),
                   check=False, timeout=60)
    said = " ".join(proc.stderr.split())
    assert proc.returncode == 2 and "factory coordinator --listen" in said and "factory worker --connect" in said, proc.stderr
    assert not (tmp_path / "runs").exists()
