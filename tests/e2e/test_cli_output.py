"""Output for people and for pipes: stdout holds only a command's result (its JSON line parses
as a whole, no native print of pybullet or EGL reaches it), logs go to stderr at the level -q/-v
choose (passed on to the workers `up` starts), tables off a terminal are neither wrapped nor cut,
a rerun of a finished run says it is complete, a changed --scenes names the field, and
`config check` / `config show` / `open_run` do what docs/ say."""

from __future__ import annotations

import json
import re
import tomllib

import numpy as np
import pytest
from conftest import ROOT
from factory_helpers import factory, write_config

from factory.scene.load import load_config
from factory.store import open_run

NATIVE = ("pybullet build time", "Destroy EGL", "EGL device choice", "argv[0]")


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """One finished one-scene run (two small views) and the `up` that made it; the folder's name
    is long so that a table title is wider than 80 columns."""
    tmp = tmp_path_factory.mktemp("out")
    config = write_config(tmp, name="tiny", scenes=1, objects=("duck", "mug"), max_objects=2, lighting=False)
    out = tmp / ("a-folder-name-long-enough-that-a-title-is-wider-than-eighty-columns-" * 2)
    up = ("up", "--config", str(config), "--workers", "1", "--out", str(out))
    proc = factory(*up, timeout=240)
    return {"config": config, "out": out, "up": up, "proc": proc, "run": out / "tiny"}


def test_up_prints_one_json_result_and_no_native_noise(made):
    proc = made["proc"]
    for noise in NATIVE:
        assert noise not in proc.stdout and noise not in proc.stderr, noise  # default level: not even on stderr
    assert "signal 15" not in proc.stderr, proc.stderr  # a worker's usual end is logged at INFO
    result = json.loads(proc.stdout)  # the whole of stdout: `factory up ... | jq` works
    assert result["scenes"] == 1 and result["images"] == 2 and result["already_complete"] is False


PRINTS_NATIVELY = """
import ctypes, os, sys
import factory.cli.config as c
check = c._cmd_check
def noisy(args):
    os.write(1, b"native write\\n")  # as the EGL plugin writes its GL strings
    ctypes.CDLL(None).printf(b"Destroy EGL OpenGL window.\\n")  # buffered in libc: written at exit
    return check(args)
c._cmd_check = noisy
sys.argv = ["factory", *sys.argv[1:]]
from factory.cli import main
sys.exit(main())
"""


@pytest.mark.parametrize("level", [[], ["-v"]])
def test_what_native_code_writes_to_stdout_never_reaches_it(level: list[str]):
    """File descriptor 1 is not the results' stdout: a native write during a command, or one
    flushed at exit, goes to stderr at -v and nowhere otherwise."""
    import subprocess
    import sys

    from factory_helpers import env

    proc = subprocess.run([sys.executable, "-c", PRINTS_NATIVELY, *level, "config", "check", str(ROOT / "examples" / "tabletop.toml"),
                           "--json"], cwd=ROOT, env=env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["ok"] is True
    assert ("native write" in proc.stderr and "Destroy EGL" in proc.stderr) == bool(level), proc.stderr


def test_rerun_of_a_finished_run_says_it_is_complete(made):
    proc = factory(*made["up"], timeout=120)
    result = json.loads(proc.stdout)
    assert result["already_complete"] is True and result["images_per_s"] is None and result["images"] == 2
    assert "is already complete: 1 scene, 2 images" in proc.stderr, proc.stderr
    from factory_helpers import free_endpoint

    coordinator = ("coordinator", *made["up"][1:3], "--runs", str(made["out"]), "--listen", free_endpoint())
    proc = factory(*coordinator, timeout=120)  # the same from a coordinator for remote workers: it does not wait for any
    result = json.loads(proc.stdout)
    assert result["already_complete"] is True and result["images"] == 2 and "is already complete" in proc.stderr, proc.stderr


def test_changed_scenes_on_an_existing_run_names_the_field(made):
    proc = factory(*made["up"], "--scenes", "3", check=False, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "num_scenes: the run has 1, this command asks 3" in proc.stderr, proc.stderr
    assert proc.stdout == ""


def test_inspect_off_a_terminal_keeps_lines_whole(made):
    proc = factory("inspect", str(made["run"]), "--json")
    summ = json.loads(proc.stdout)
    lines = proc.stderr.splitlines()
    assert any(f"{made['run']}: 1 shard" in line for line in lines), proc.stderr  # one line, however wide
    assert "…" not in proc.stderr and "..." not in proc.stderr  # no cell cut to fit

    def cells(line: str) -> list[str]:
        return [c for c in re.split(r"[\s│┃|]+", line) if c]
    for name, n in summ["images_per_class"].items():  # a table row each, not a dict split mid-entry
        assert any(cells(line)[:2] == [name, str(n)] for line in lines), proc.stderr
    steps = summ["settle_steps"]
    assert all(len(repr(v).split(".")[-1]) <= 3 for v in steps.values() if isinstance(v, float)), steps


def test_preview_prints_only_its_result(made, tmp_path):
    proc = factory("preview", "--config", str(made["config"]), "--out", str(tmp_path / "p.png"))
    info = json.loads(proc.stdout)
    assert info["views"] == 2
    assert not any(noise in proc.stdout for noise in NATIVE)


def test_verbose_reaches_the_workers_and_quiet_keeps_only_errors(made, tmp_path):
    proc = factory("-v", "up", "--config", str(made["config"]), "--workers", "1", "--out", str(tmp_path / "v"), timeout=240)
    json.loads(proc.stdout)  # native prints go to stderr at -v, never to stdout
    assert "INFO factory.queue.worker: worker local-tiny-0 serves" in proc.stderr, proc.stderr
    quiet = factory("-q", "preview", "--config", str(made["config"]), "--out", str(tmp_path / "q.png"))
    json.loads(quiet.stdout)
    assert "wrote" not in quiet.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("num_scenes = 0\n")
    err = factory("-q", "config", "check", str(bad), check=False)
    assert err.returncode == 2 and "error:" in err.stderr and err.stdout == ""


def test_json_commands_print_one_parsable_line(made, tmp_path):
    for args in (("certs", str(tmp_path / "secure"), "--host", "localhost"),
                 ("config", "check", str(made["config"]), "--json"),
                 ("export", "coco", str(made["run"]), str(tmp_path / "coco"))):
        proc = factory(*args)
        json.loads(proc.stdout)


def test_version():
    from factory import __version__

    assert factory("--version").stdout.strip() == f"factory {__version__}"


def test_config_check_and_show(tmp_path):
    example = ROOT / "examples" / "tabletop.toml"
    ok = factory("config", "check", str(example))
    assert ok.stdout.startswith(f"OK {example}: run tabletop, ") and ok.stdout.count("\n") == 1
    shown = factory("config", "show", str(example)).stdout
    data = tomllib.loads(shown)
    assert data["physics"]["timestep_hz"] == 240.0  # a default the file does not write
    (tmp_path / "shown.toml").write_text(shown)
    a = json.loads(load_config(example, validate_meshes=False).to_json())
    b = json.loads(load_config(tmp_path / "shown.toml", validate_meshes=False).to_json())
    a.pop("source"), b.pop("source")
    assert a == b
    bad = tmp_path / "bad.toml"
    bad.write_text(example.read_text().replace("[camera]", "[camera]\nfocal = 3"))
    for action in ("check", "show"):
        proc = factory("config", action, str(bad), check=False)
        assert proc.returncode == 2 and "camera.focal: unknown field" in proc.stderr, proc.stderr


def test_open_run_reads_views_as_arrays(made):
    run = open_run(made["run"])
    assert run.scenes == [0] and len(run) == 2 and run.class_names
    views = list(run)
    assert [(v.scene, v.view) for v in views] == [(0, 0), (0, 1)]
    v = views[0]
    h, w = v.labels.height, v.labels.width
    assert v.image.shape == (h, w, 3) and v.image.dtype == np.uint8
    assert v.depth_m.shape == (h, w) and v.depth_m.dtype == np.float32 and v.depth_m.max() > 0
    assert v.mask.shape == (h, w) and v.K.shape == (3, 3) and v.T_world_cam.shape == (4, 4)
    for o in v.objects:
        assert o.class_name in run.class_names and run.class_names.index(o.class_name) + 1 == o.class_id
        assert v.masks[o.instance_id].sum() == o.px_count_visib
        assert o.T_cam_obj is not None and o.T_cam_obj.shape == (4, 4)
    assert [x.view for x in run.scene(0)] == [0, 1]
    assert run.config["name"] == "tiny"
    with pytest.raises(FileNotFoundError):
        open_run(made["out"] / "nothing")
