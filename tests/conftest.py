from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PHYSIM_CACHE", str(ROOT / ".cache"))
if os.environ.get("PYTEST_XDIST_WORKER"):
    # several test processes share the cores: one OpenMP thread each (torch, open3d), inherited
    # by the worker processes the tests start; busy-waiting thread pools would only contend
    os.environ.setdefault("OMP_NUM_THREADS", "1")


# The modules whose tests take longest, longest first (docs/testing.md lists them). `make test`
# runs the suite on four processes, a module to a process (pytest-xdist's loadscope: a module's
# shared fixtures are made once). xdist's own loadscope reorders modules by their number of tests
# and hands a process its next module while two of its tests are still to run, which stacked the
# long modules (few tests each) behind one another on one process; `LongFirstScheduling` keeps
# this order and hands a module out only when a process is on its last test.
LONG_FIRST = ("e2e/test_factory.py", "e2e/test_experiment.py", "integration/test_training.py", "e2e/test_label.py",
              "e2e/test_pipelines.py", "integration/test_label_robustness.py", "integration/test_scenes.py",
              "e2e/test_hosts.py", "e2e/test_security.py", "integration/test_register_apc.py", "e2e/test_fuzz.py",
              "e2e/test_label_secure.py", "e2e/test_selflearn.py", "e2e/test_selflearn_real.py", "e2e/test_reality_runs.py",
              "integration/test_register_lmo.py", "e2e/test_label_instances.py", "integration/test_label_exactness.py")


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        path = item.path.as_posix()
        return next((i for i, m in enumerate(LONG_FIRST) if path.endswith(m)), len(LONG_FIRST))

    items.sort(key=rank)  # stable: within a module, and among the rest, the order stays as written


class _LongFirst:
    """The xdist hook, registered only where xdist is loaded (`-p no:xdist` would call it unknown)."""

    @staticmethod
    def pytest_xdist_make_scheduler(config: pytest.Config, log: Any) -> Any:
        if config.getvalue("dist") != "loadscope":
            return None
        from xdist.scheduler.loadscope import LoadScopeScheduling

        class LongFirstScheduling(LoadScopeScheduling):
            """loadscope in collection order, a module handed out only when a process has one test
            left (a process needs its next test before it starts the current one)."""

            def __init__(self, config: pytest.Config, log: Any = None) -> None:
                config.option.loadscopereorder = False
                super().__init__(config, log)

            def _reschedule(self, node: Any) -> None:
                if node.shutting_down or node not in self.registered_collections:
                    return
                if not self.workqueue:
                    node.shutdown()
                    return
                if self._pending_of(self.assigned_work[node]) > 1:
                    return
                self._assign_work_unit(node)

        return LongFirstScheduling(config, log)


def pytest_configure(config: pytest.Config) -> None:
    if config.pluginmanager.hasplugin("xdist"):
        config.pluginmanager.register(_LongFirst(), "long-first-scheduling")
    if not hasattr(config, "workerinput"):  # the controller (or the only process), before any test process starts
        _warm_model_cache()


def _warm_model_cache() -> None:
    """The suite's models prepared into the shared cache once, by two processes (tests/warm_cache.py),
    before the tests start; skipped while the cache holds them for these meshes and this code."""
    import hashlib
    import subprocess

    stamp_of = hashlib.sha256()
    for f in (ROOT / "tests" / "warm_cache.py", ROOT / "factory" / "scene" / "meshes.py", *sorted((ROOT / "examples").glob("*.toml"))):
        stamp_of.update(f.read_bytes())
    stamp = Path(os.environ["PHYSIM_CACHE"]) / f"warm-{stamp_of.hexdigest()[:16]}"
    if stamp.is_file():
        return
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, str(ROOT / "tests" / "warm_cache.py"), str(k), "2"], env=env) for k in range(2)]
    if all(p.wait() == 0 for p in procs):
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.touch()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Any:
    """With PHYSIM_TEST_CPU=FILE, each test's CPU seconds (its process and the subprocesses it
    waited for; the set-up and teardown of the shared fixtures it was first or last to use
    included) are appended to FILE as JSON lines: where the suite's time goes."""
    out = os.environ.get("PHYSIM_TEST_CPU")
    if not out:
        return (yield)
    import json
    import resource

    def cpu() -> float:
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

    t0, w0 = cpu(), time.perf_counter()
    try:
        return (yield)
    finally:
        with open(out, "a") as f:
            f.write(json.dumps({"test": item.nodeid, "cpu_s": round(cpu() - t0, 2),
                                "wall_s": round(time.perf_counter() - w0, 2)}) + "\n")


def table_config(**over: Any) -> dict[str, Any]:
    """A small table-top configuration as a TOML-shaped dict."""
    cfg: dict[str, Any] = {
        "name": "test-table",
        "seed": 1,
        "num_scenes": 3,
        "objects": [{"builtin": n} for n in ("duck", "mug", "lego", "jenga", "soccerball", "random_000")],
        "surface": {"kind": "table", "size": [0.5, 0.5, 0.05]},
        "camera": {"fx": 615.0, "fy": 615.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480, "near": 0.05, "far": 3.0},
        "cameras": {"look_at": [{"eye": [0.5, 0.0, 0.5], "target": [0, 0, 0]}, {"eye": [0.0, -0.5, 0.5], "target": [0, 0, 0]}]},
        "scene": {"objects": [3, 5]},
    }
    cfg.update(over)
    return cfg


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real data beside the checkout (always there, CI included): a missing folder is a
    failure, not a skip."""
    if not SHARED.is_dir():
        pytest.fail(f"{SHARED} is missing: the real-data tests need ../shared/data beside the checkout")
    return SHARED


@pytest.fixture(scope="session")
def renderer():  # type: ignore[no-untyped-def]
    from factory.backends.render.renderer import Renderer

    r = Renderer("auto")
    yield r
    r.close()


@pytest.fixture(scope="module", autouse=True)
def _module_folders_removed(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """The folders a module's fixtures make with `tmp_path_factory` (runs shared by its tests) are
    removed when the module ends, unless one of its tests failed: a session's disk use stays that
    of one module, not the sum of all."""
    made: list[Path] = []
    mktemp = tmp_path_factory.mktemp

    def recording(basename: str, numbered: bool = True) -> Path:
        path = mktemp(basename, numbered)
        made.append(path)
        return path

    failed = request.session.testsfailed
    tmp_path_factory.mktemp = recording  # type: ignore[method-assign]
    yield
    del tmp_path_factory.mktemp  # the class's own again
    if request.session.testsfailed == failed:
        for path in made:
            shutil.rmtree(path, ignore_errors=True)


def _mapped_files() -> set[str]:
    """Every file another live process maps or holds open (this one keeps the segments of the
    peers its own sessions heard from mapped to the end: eclipse-zenoh/zenoh#2787)."""
    held: set[str] = set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            held.update(line.split(None, 5)[5].strip() for line in (proc / "maps").read_text().splitlines() if line.count(" ") >= 5)
            held.update(os.readlink(fd) for fd in (proc / "fd").iterdir())
        except (OSError, IndexError):
            continue
    return held


@pytest.fixture(scope="session", autouse=True)
def _orphaned_shared_memory_removed():  # type: ignore[no-untyped-def]
    """The factory's sessions have zenoh's shared memory off (`make_config`), but a session the
    tests open from a raw zenoh config (the security tests' clients) or a config file that turns it
    on keeps large payloads in /dev/shm segments (16 MiB each), and a process killed with SIGKILL
    leaves its segments behind. At the end of the session the segments made during it that no
    other live process maps are removed."""
    shm = Path("/dev/shm")
    start = time.time() - 1
    yield
    if not shm.is_dir():
        return
    held = _mapped_files()
    for seg in shm.glob("*.zenoh"):
        try:
            if seg.stat().st_mtime >= start and str(seg) not in held:
                seg.unlink()
        except OSError:
            continue
