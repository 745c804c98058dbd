"""Shared helpers for end-to-end tests: small configs, subprocesses, dataset comparison."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

from conftest import ROOT

from factory.store.dataset import read_views
from factory.store.reader import iter_messages
from schemas import physim_pb2 as pbm

CAMERA_320 = """[camera]
fx = 300.0
fy = 300.0
cx = 159.5
cy = 119.5
width = 320
height = 240
"""  # the small configurations' camera: 320x240

SMALL_CONFIG = """
name = "{name}"
seed = {seed}
num_scenes = {scenes}
{objects}
[surface]
kind = "table"
size = [{table}, {table}, 0.05]
{camera}[cameras]
look_at = [{{ eye = [{eye}, 0.0, {eye}], target = [0, 0, 0] }}, {{ eye = [0.0, -{eye}, {eye}], target = [0, 0, 0] }}]
[scene]
objects = [2, {max_objects}]
[lighting]
enabled = {lighting}
"""


def write_config(folder: Path, name: str = "small", scenes: int = 4, *, seed: int = 21,
                 objects: tuple[str, ...] = ("duck", "mug", "lego", "soccerball"), table: float = 0.35,
                 eye: float = 0.45, max_objects: int = 4, lighting: bool = True) -> Path:
    """A small table-top configuration (320x240, two cameras) written as TOML."""
    p = folder / f"{name}.toml"
    objs = "\n".join(f'[[objects]]\nbuiltin = "{o}"' for o in objects)
    p.write_text(SMALL_CONFIG.format(camera=CAMERA_320, name=name, seed=seed, scenes=scenes, objects=objs, table=table, eye=eye,
                                     max_objects=max_objects, lighting=str(lighting).lower()))
    return p


def env(extra_path: str | None = None) -> dict[str, str]:
    e = dict(os.environ)
    paths = [str(ROOT)] + ([extra_path] if extra_path else [])
    e["PYTHONPATH"] = os.pathsep.join(paths + [e.get("PYTHONPATH", "")])
    e["PYTHONUNBUFFERED"] = "1"
    return e


def factory(*args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "factory.cli", *args], cwd=ROOT, env=env(), capture_output=True,
                          text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"factory {' '.join(args)} exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
    return proc


def last_json(stdout: str) -> dict:
    line = [x for x in stdout.splitlines() if x.startswith("{") or x.startswith("[")][-1]
    return json.loads(line)


def spawn_worker(endpoint: str, worker_id: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "factory.cli", "worker", "--connect", endpoint, "--id", worker_id, "--exit-when-done", *extra],
        cwd=ROOT, env=env(str(ROOT / "tests" / "e2e")), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def dataset(folder: Path) -> dict:
    """Per scene and view: label message bytes and image bytes; plus settled scene states."""
    out: dict = {}
    copies: dict = {}
    for m in iter_messages(folder, decode=False):  # an independent count: a second copy of a view would show here
        if m.topic.startswith("/cam") or m.topic == "/provenance":
            key = (m.topic, m.log_time_ns) if m.topic != "/provenance" else (m.topic, pbm.Provenance.FromString(m.data).job_id)
            copies[key] = copies.get(key, 0) + 1
    twice = {k: n for k, n in copies.items() if n > 1}
    assert not twice, f"stored more than once: {sorted(twice)[:5]}"
    for (scene, view), v in read_views(folder).items():
        out[(scene, view)] = (v.labels.SerializeToString(), v.rgb_png, v.depth_mm, v.mask)
    states = {}
    for m in iter_messages(folder, {"/scene_state"}):
        assert m.message.scene_index not in states, f"scene {m.message.scene_index} stored twice"
        states[m.message.scene_index] = m.data
    out["states"] = states
    return out


def wait_for(pred, timeout_s: float, what: str, poll_s: float = 0.05):  # type: ignore[no-untyped-def]
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s}s waiting for {what}")


MESH_FOLDER_CONFIG = """
name = "fetched"
seed = 5
num_scenes = 2
[[objects]]
path = "meshes/duck.obj"
scale = 0.05
collision = "meshes/duck_vhacd.obj"
[[objects]]
path = "meshes/soccerball.obj"
scale = 0.07
collision = "hull"
[surface]
kind = "table"
size = [0.35, 0.35, 0.05]
{camera}[cameras]
look_at = [{{ eye = [0.45, 0.0, 0.45], target = [0, 0, 0] }}]
[scene]
objects = [2, 3]
"""


def mesh_folder_config(folder: Path) -> Path:
    """Two pybullet_data meshes (with materials, textures, a collision file) copied to
    folder/meshes and a config `fetched.toml` that names them by path; returns the mesh folder."""
    import pybullet_data

    src = Path(pybullet_data.getDataPath())
    meshes = folder / "meshes"
    meshes.mkdir(parents=True)
    for name in ("duck.obj", "duck.mtl", "duckCM.png", "duck_vhacd.obj", "soccerball.obj", "soccerball.mtl", "colors16.png"):
        shutil.copy(src / name, meshes / name)
    (folder / "fetched.toml").write_text(MESH_FOLDER_CONFIG.format(camera=CAMERA_320))
    return meshes


def made_once(tmp_path_factory, name: str, make) -> Path:  # type: ignore[no-untyped-def]
    """A folder that `make(folder)` fills once for the whole suite, whichever test process asks
    first (the others wait on a lock beside it and read it as it is): for inputs that several
    modules only read, such as the real APC scene's label run. It lives beside the processes'
    own temporary folders, which their modules remove as they end."""
    import fcntl

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # shared by the test processes of this session
    folder = root / "made-once" / name
    folder.parent.mkdir(parents=True, exist_ok=True)
    with open(folder.parent / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (folder.parent / f"{name}.done").is_file():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            make(folder)
            (folder.parent / f"{name}.done").touch()
    return folder


def apc_capture_and_labels(tmp_path_factory, shared_data: Path) -> tuple[Path, Path, dict]:  # type: ignore[no-untyped-def]
    """The real APC shelf scene imported, and its `factory label --boxes gt` run with the bin scan
    (examples/apc_shelf.toml), made once for the suite: (capture, label run, the label command's JSON)."""
    from factory.experiments.importers import import_apc

    capture = made_once(tmp_path_factory, "apc-real", lambda f: import_apc(shared_data / "apc" / "shelf-scene-0000", f / "apc-real")) / "apc-real"

    def label(folder: Path) -> None:
        proc = factory("label", "--on", str(capture), "--config", str(ROOT / "examples" / "apc_shelf.toml"), "--boxes", "gt",
                       "--out", str(folder / "apc-auto"), "--background", str(shared_data / "apc" / "bins" / "binB.ply"), timeout=600)
        (folder / "label.json").write_text(json.dumps(last_json(proc.stdout)))

    labels = made_once(tmp_path_factory, "apc-auto", label)
    return capture, labels / "apc-auto", json.loads((labels / "label.json").read_text())


FOUR_CAMERA_PILE = """
name = "{name}"
seed = {seed}
num_scenes = 1
{objects}
[surface]
kind = "table"
size = [0.4, 0.4, 0.05]
{camera}[cameras]
look_at = [{{ eye = [0.45, 0.0, 0.45], target = [0, 0, 0] }}, {{ eye = [0.0, 0.45, 0.45], target = [0, 0, 0] }},
           {{ eye = [-0.45, 0.0, 0.45], target = [0, 0, 0] }}, {{ eye = [0.0, -0.45, 0.45], target = [0, 0, 0] }}]
[scene]
objects = [{count}, {count}]
drop_region_m = [0.16, 0.16]
[lighting]
enabled = false
"""


def reality_pile(folder: Path, name: str, seed: int, objects: str, count: int) -> tuple[Path, Path]:
    """A one-pile configuration seen by four cameras at 320x240 (`objects`: its [[objects]]
    tables; `count` of them in the pile) and its `reality` capture, made by one worker through a
    coordinator: (configuration, capture run)."""
    from factory.coordinator import Coordinator
    from factory.pipelines.generate import make_pipeline
    from factory.scene.load import load_config

    config = folder / f"{name}.toml"
    config.write_text(FOUR_CAMERA_PILE.format(camera=CAMERA_320, name=name, seed=seed, objects=objects.strip(), count=count))
    cfg, pipe = make_pipeline(load_config(config), "reality")
    endpoint = free_endpoint()
    with Coordinator(cfg, folder / "captures", listen=[endpoint], lease_s=30.0, pipeline=pipe) as coord:
        proc = spawn_worker(endpoint, f"{name}-capture")
        assert coord.wait(timeout_s=120), "the reality run did not finish"
        proc.wait(timeout=30)
    return config, folder / "captures" / cfg.name
