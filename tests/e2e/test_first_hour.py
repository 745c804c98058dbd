"""A new user's first hour (issue 24): every mistake is one clear line on stderr, exit 2, with
nothing left behind; no command hangs or asks the wrong place; errors print as written."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, SHARED
from factory_helpers import CAMERA_320, SMALL_CONFIG, env, factory, free_endpoint, last_json, wait_for, write_config

from factory.errors import ConfigError, FactoryError


def _one_error(proc: subprocess.CompletedProcess) -> str:
    """The run failed as a user error should: exit 2, no traceback, one `error:` line; that line."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr[-4000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-4000:]
    lines = [x for x in proc.stderr.splitlines() if x.startswith("error:")]
    assert len(lines) == 1, proc.stderr[-4000:]
    return lines[0]


def _held_port() -> socket.socket:
    """A loopback port someone else listens on."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s


# ---------------------------------------------------------------- a port in use
@pytest.mark.parametrize("command", ["coordinator", "up"])
def test_a_port_in_use_is_one_line_and_leaves_nothing(tmp_path: Path, command: str) -> None:
    cfg = write_config(tmp_path, scenes=1)
    out = tmp_path / "runs"
    with _held_port() as held:
        port = held.getsockname()[1]
        where = ["--listen", f"tcp/127.0.0.1:{port}"] if command == "coordinator" else ["--port", str(port), "--workers", "1"]
        proc = factory(command, "--config", str(cfg), "--out", str(out), *where, check=False, timeout=60)
    line = _one_error(proc)
    assert f"address tcp/127.0.0.1:{port} is in use" in line, line
    assert "coordinator for run" not in proc.stderr  # it never said it started
    assert not out.exists()  # no run folder, no jobs.sqlite


def test_a_coordinator_whose_session_cannot_open_removes_the_folder_it_made(tmp_path: Path) -> None:
    """Zenoh's own failure to listen (the port taken after the check) is the same one line."""
    from conftest import table_config

    from factory.coordinator import Coordinator
    from factory.coordinator.address import local_endpoint, noted_addresses
    from factory.pipelines.generate import NoopPipeline
    from factory.scene.load import parse_config

    cfg = parse_config(table_config(name="taken"))
    with _held_port() as held:
        endpoint = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        coord = Coordinator(cfg, tmp_path, listen=[endpoint], pipeline=NoopPipeline(2))
        assert (tmp_path / "taken" / "jobs.sqlite").exists()
        with pytest.raises(FactoryError, match=f"address {endpoint} is in use"):
            coord.start()
    assert not (tmp_path / "taken").exists()
    # a coordinator that serves notes where it listens, and forgets it when it closes
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path, listen=[endpoint], pipeline=NoopPipeline(2)):
        [noted] = noted_addresses(tmp_path)
        assert (noted.run, noted.endpoints, noted.secure) == ("taken", (endpoint,), False)
        assert noted_addresses(tmp_path, "other") == [] and noted_addresses(tmp_path / "taken") == [noted]
    assert noted_addresses(tmp_path) == []
    assert local_endpoint("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447" and local_endpoint("tls/[::]:1") == "tls/[::1]:1"


def test_a_note_left_by_a_killed_coordinator_is_skipped(tmp_path: Path) -> None:
    from factory.coordinator.address import ADDRESS_FILE, noted_addresses

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    (tmp_path / "r").mkdir()
    note = {"run": "r", "endpoints": ["tcp/127.0.0.1:1"], "secure": False, "pid": int(gone.stdout), "host": socket.gethostname()}
    (tmp_path / "r" / ADDRESS_FILE).write_text(json.dumps(note))
    assert noted_addresses(tmp_path) == []
    (tmp_path / "r" / ADDRESS_FILE).write_text(json.dumps({**note, "pid": os.getpid()}))
    assert [a.run for a in noted_addresses(tmp_path)] == ["r"]


# ---------------------------------------------------------------- imports of incomplete folders
def _apc_copy(tmp_path: Path, without: str) -> Path:
    """The real APC scene, linked file by file, without one of its files."""
    src = SHARED / "apc" / "shelf-scene-0000"
    dst = tmp_path / "scene"
    (dst / "segm").mkdir(parents=True)
    for p in [*src.glob("*"), *(src / "segm").glob("*")]:
        if p.is_file() and p.relative_to(src).as_posix() != without:
            (dst / p.relative_to(src)).symlink_to(p)
    return dst


@pytest.mark.parametrize("without", ["cam.info.txt", "frame-000003.depth.png", "segm/frame-000002.segm.png"])
def test_import_apc_of_an_incomplete_folder_names_the_file(tmp_path: Path, without: str) -> None:
    scene = _apc_copy(tmp_path, without)
    out = tmp_path / "runs" / "apc"
    line = _one_error(factory("import", "apc", str(scene), "--out", str(out), check=False, timeout=60))
    assert str(scene / without) in line and "missing" in line, line
    assert not out.exists()


def test_import_of_a_missing_folder(tmp_path: Path) -> None:
    for fmt in ("apc", "bop"):
        line = _one_error(factory("import", fmt, str(tmp_path / "nowhere"), "--out", str(tmp_path / "out"), check=False, timeout=60))
        assert f"{tmp_path / 'nowhere'}: no such folder" in line, line
    assert not (tmp_path / "out").exists()


def _bop_scene(folder: Path) -> Path:
    """A one-frame BOP scene folder without images."""
    folder.mkdir(parents=True)
    (folder / "scene_gt.json").write_text(json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                                                            "cam_t_m2c": [0, 0, 500]}]}))
    (folder / "scene_gt_info.json").write_text(json.dumps({"0": [{"bbox_obj": [10, 10, 20, 20], "bbox_visib": [10, 10, 20, 20],
                                                                 "visib_fract": 1.0, "px_count_all": 300, "px_count_visib": 300}]}))
    (folder / "scene_camera.json").write_text(json.dumps({"0": {"cam_K": [500, 0, 320, 0, 500, 240, 0, 0, 1], "depth_scale": 1.0}}))
    return folder


def test_import_bop_without_images_or_with_a_broken_one_writes_nothing(tmp_path: Path) -> None:
    scene = _bop_scene(tmp_path / "bop" / "000002")
    out = tmp_path / "runs" / "bop"
    line = _one_error(factory("import", "bop", str(scene), "--out", str(out), check=False, timeout=60))
    assert str(scene / "rgb" / "000000.png") in line and "missing" in line, line
    assert not out.exists()
    (scene / "rgb").mkdir()
    (scene / "rgb" / "000000.png").write_text("not a png")  # read while writing: the half-made run is removed
    line = _one_error(factory("import", "bop", str(scene), "--out", str(out), check=False, timeout=60))
    assert str(scene / "rgb" / "000000.png") in line and "not a readable image" in line, line
    assert not out.exists()
    (scene / "scene_gt_info.json").unlink()
    line = _one_error(factory("import", "bop", str(scene), "--out", str(out), check=False, timeout=60))
    assert str(scene / "scene_gt_info.json") in line and "missing" in line, line


# ---------------------------------------------------------------- preview's scene index
@pytest.mark.parametrize(("scene", "words"), [("-3", ["argument --scene", "at least 0", "-3"]),
                                              ("4", ["--scene 4", "4 scenes", "give 0 to 3"])])
def test_preview_of_a_scene_the_run_does_not_have(tmp_path: Path, scene: str, words: list[str]) -> None:
    cfg = write_config(tmp_path, scenes=4)
    proc = factory("preview", "--config", str(cfg), "--out", str(tmp_path / "p.png"), "--scene", scene, check=False, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "ValueError" not in proc.stderr, proc.stderr[-3000:]
    text = " ".join(proc.stderr.split())
    assert all(w in text for w in words), text
    assert not (tmp_path / "p.png").exists()


# ---------------------------------------------------------------- status finds the coordinator
def _serve(tmp_path: Path, endpoint: str, *extra: str) -> subprocess.Popen:
    cfg = write_config(tmp_path, scenes=1)
    return subprocess.Popen([sys.executable, "-m", "factory.cli", "coordinator", "--config", str(cfg), "--runs", str(tmp_path / "runs"),
                             "--listen", endpoint, "--keep-serving", *extra],
                            cwd=ROOT, env=env(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


def test_status_without_connect_finds_the_coordinator_of_the_out_folder(tmp_path: Path) -> None:
    from factory.cli.common import listening

    runs = tmp_path / "runs"
    if not listening("tcp/127.0.0.1:7447"):  # (another coordinator on the default port would be asked instead)
        line = _one_error(factory("status", "--runs", str(runs), check=False, timeout=60))
        assert "no running coordinator found" in line and "--connect ENDPOINT" in line and "--runs DIR" in line, line
    coord = _serve(tmp_path, free_endpoint())
    try:
        wait_for(lambda: coord.poll() is not None or (runs / "small" / ".coordinator.json").exists(), 60, "the coordinator's note")
        assert coord.poll() is None, coord.stderr.read() if coord.stderr else ""
        [st] = last_json(factory("status", "--runs", str(runs), "--json", timeout=60).stdout)
        assert st["run"] == "small" and st["counts"]["simulate"]["queued"] == 1
        [st] = last_json(factory("status", "--runs", str(runs / "small"), "--run", "small", "--json", timeout=60).stdout)
        assert st["run"] == "small"
    finally:
        _stop(coord)
    if not listening("tcp/127.0.0.1:7447"):  # killed: its note names a process that is gone
        line = _one_error(factory("status", "--runs", str(runs), check=False, timeout=60))
        assert "no running coordinator found" in line, line


@pytest.mark.slow
def test_status_against_a_secure_coordinator_says_who_refused(tmp_path: Path) -> None:
    sec = tmp_path / "sec"
    factory("certs", str(sec))
    endpoint = free_endpoint().replace("tcp/", "tls/")
    runs = tmp_path / "runs"
    coord = _serve(tmp_path, endpoint, "--secure", str(sec))
    reader = str(sec / "clients" / "reader.json5")
    try:
        wait_for(lambda: coord.poll() is not None or (runs / "small" / ".coordinator.json").exists(), 60, "the coordinator's note")
        assert coord.poll() is None
        # found under --out, without credentials: says which to give
        line = _one_error(factory("status", "--runs", str(runs), check=False, timeout=60))
        assert "serves TLS with credentials" in line and "--zenoh-config" in line and "reader" in line, line
        # no credentials: the coordinator refused the connection (not "cannot reach")
        line = _one_error(factory("status", "--connect", endpoint, check=False, timeout=60))
        assert f"the coordinator at {endpoint} refused the connection: no credentials given" in line, line
        # a wrong password
        wrong = json.loads(Path(reader).read_text())
        wrong["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
        (tmp_path / "wrong.json5").write_text(json.dumps(wrong))
        line = _one_error(factory("status", "--connect", endpoint, "--zenoh-config", str(tmp_path / "wrong.json5"), check=False, timeout=60))
        assert "refused the connection" in line and "wrong user or password" in line, line
        # the worker's credentials connect, but its role may not ask for status
        line = _one_error(factory("status", "--connect", endpoint, "--zenoh-config", str(sec / "clients" / "worker.json5"),
                                  check=False, timeout=60))
        assert "refused the status query of user 'worker'" in line and "reader or admin role" in line, line
        # the reader's: the counts, found under --out too
        [st] = last_json(factory("status", "--runs", str(runs), "--zenoh-config", reader, "--json", timeout=60).stdout)
        assert st["run"] == "small"
    finally:
        _stop(coord)


# ---------------------------------------------------------------- a scene that keeps no object
def _giant_config(folder: Path) -> Path:
    """Built-in soccer balls given `scale = 1.0` (their own is 0.07): far too big for the table."""
    objects = '[[objects]]\nbuiltin = "soccerball"\nscale = 1.0'
    p = folder / "giant.toml"
    p.write_text(SMALL_CONFIG.format(camera=CAMERA_320, name="giant", seed=3, scenes=1, objects=objects, table=0.35, eye=0.45, max_objects=3,
                                     lighting="false"))
    return p


def test_preview_warns_when_the_scene_keeps_no_object(tmp_path: Path) -> None:
    proc = factory("preview", "--config", str(_giant_config(tmp_path)), "--out", str(tmp_path / "p.png"), timeout=120)
    text = " ".join(proc.stderr.split())
    assert "warning: scene 0 keeps no object" in text and "check each object's scale" in text, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1])["labelled_objects"] == 0


@pytest.mark.slow
def test_up_warns_when_a_scene_keeps_no_object(tmp_path: Path) -> None:
    proc = factory("up", "--config", str(_giant_config(tmp_path)), "--out", str(tmp_path / "runs"), "--workers", "1", timeout=300)
    text = " ".join(proc.stderr.split())
    assert "warning: scene 0 keeps no object" in text and "check each object's scale" in text, proc.stderr[-3000:]
    assert last_json(proc.stdout)["empty_scenes"] == [0]


# ---------------------------------------------------------------- messages print as written
BASE = SMALL_CONFIG.format(camera=CAMERA_320, name="bad", seed=1, scenes=1, objects='[[objects]]\nbuiltin = "duck"', table=0.35, eye=0.45,
                           max_objects=3, lighting="false")


def _with(table: str, line: str) -> str:
    """BASE with `line` added to `table` ("" for the top level, before any table)."""
    if not table:
        return f"{line}\n{BASE}"
    head = f"[{table}]\n"
    return BASE.replace(head, head + line + "\n") if head in BASE else f"{BASE}\n{head}{line}\n"


CASES = {
    "no objects": ('name = "empty"\n', ["[[objects]]", "[objects_from]"]),
    "objects reversed": (BASE.replace("objects = [2, 3]", "objects = [4, 2]"), ["[min, max]", "got [4, 2]"]),
    "objects zero": (BASE.replace("objects = [2, 3]", "objects = [0, 3]"), ["[min, max]", "got [0, 3]"]),
    "lighting range": (_with("lighting", "intensity = [2, 1]"), ["[min, max] with min <= max", "got [2, 1]"]),
    "surface size": (BASE.replace("size = [0.35, 0.35, 0.05]", "size = [0, 1, 1]"), ["got [0, 1, 1]"]),
    "millimetre surface": (BASE.replace("size = [0.35, 0.35, 0.05]", "size = [350, 350, 50]"), ["[350, 350, 50] looks like millimetres"]),
    "distractor count": (_with("distractors", "count = [3, 1]"), ["[min, max]", "got [3, 1]"]),
    "hue shift": (_with("reality", "hue_shift_deg = 200"), ["within [0, 180] degrees, got 200"]),
    "mesh without scale": (BASE.replace('builtin = "duck"', 'path = "duck.obj"'), ["scale: is required for mesh files", "0.001"]),
    "typo": (_with("scene", "placment = \"drop\""), ["placment", "known fields here"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_configuration_errors_print_exactly_as_written(tmp_path: Path, case: str) -> None:
    from factory.scene.load import load_config

    text, words = CASES[case]
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    if "duck.obj" in text:
        import pybullet_data

        shutil.copy(Path(pybullet_data.getDataPath()) / "duck.obj", tmp_path / "duck.obj")
    with pytest.raises(ConfigError) as raised:
        load_config(cfg)
    message = str(raised.value)
    assert all(w in message for w in words), message
    line = _one_error(factory("up", "--config", str(cfg), "--out", str(tmp_path / "runs"), check=False, timeout=60))
    assert line == f"error: {message}"
    assert not (tmp_path / "runs").exists()
