"""Blender as a child process: where its Python is, whether it has `bpy`, and one persistent
process per worker that draws scenes with Cycles (backends/render/cycles_scene.py is what it
runs). Blender's Python is an interpreter of its own (bpy pins a numpy this project's does not
take), so the worker talks to it over a pipe instead of importing it. Nothing here imports
pybullet or bpy: the worker's capability check and the CLI's stay light."""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from collections import deque
from functools import lru_cache
from pathlib import Path
from typing import Any, BinaryIO

from factory.backends.render.cycles_scene import SCRATCH_PREFIX, read_message, write_message
from factory.errors import FactoryError

log = logging.getLogger(__name__)

ENV = "PHYSIM_BLENDER_PYTHON"
DEFAULT_PYTHON = Path(__file__).resolve().parents[2] / ".venv-cycles" / "bin" / "python"
SCRIPT = Path(__file__).resolve().parent / "render" / "cycles_scene.py"
MAX_REPLY_BYTES = 16 * 1024 * 1024
STDERR_LINES = 40  # the tail of Blender's output an error quotes


class BlenderUnavailable(FactoryError):
    """No Blender Python with `bpy` where the configuration says: the cycles backend cannot run here."""


def blender_python() -> Path:
    """The interpreter that has `bpy`: $PHYSIM_BLENDER_PYTHON, else the checkout's .venv-cycles."""
    value = os.environ.get(ENV)
    return Path(value).expanduser() if value else DEFAULT_PYTHON


@lru_cache(maxsize=8)
def _probe(python: str) -> str | None:
    """Why `python` cannot run the cycles backend, or None when it can (bpy is found, not imported)."""
    if not (os.path.isfile(python) and os.access(python, os.X_OK)):
        return f"{ENV}={python} is not an executable Python"
    code = "import importlib.util, sys; sys.exit(0 if importlib.util.find_spec('bpy') else 7)"
    try:
        rc = subprocess.run([python, "-c", code], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, timeout=60).returncode
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"{ENV}={python} does not run: {exc}"
    if rc == 7:
        return f"{ENV}={python} has no bpy (pip install bpy==5.0.1 there)"
    return None if rc == 0 else f"{ENV}={python} exited {rc} when asked for bpy"


def cycles_unavailable() -> str | None:
    """Why this host cannot render with cycles, naming the interpreter and how to get one; None when it can."""
    why = _probe(str(blender_python()))
    if why is None:
        return None
    return f"{why}; `make setup` makes {DEFAULT_PYTHON.parent.parent.name}/ with bpy, or set {ENV} to a Python that has it"


def child_env() -> dict[str, str]:
    """This process's environment less what points Blender at this interpreter's packages:
    PYTHONPATH, and the library folders of its wheels that LD_LIBRARY_PATH gained (opencv adds
    its own, whose libraries keep Blender's Cycles add-on from loading)."""
    env = {**os.environ, "PYTHONNOUSERSITE": "1"}
    env.pop("PYTHONPATH", None)
    prefix = os.path.realpath(sys.prefix)
    kept = [p for p in env.get("LD_LIBRARY_PATH", "").split(os.pathsep) if p and not os.path.realpath(p).startswith(prefix)]
    if kept:
        env["LD_LIBRARY_PATH"] = os.pathsep.join(kept)
    else:
        env.pop("LD_LIBRARY_PATH", None)
    return env


def _read(stream: BinaryIO) -> dict[str, Any] | None:
    try:
        return read_message(stream, MAX_REPLY_BYTES)
    except ValueError as exc:
        raise RuntimeError(f"Blender's reply: {exc}") from None


class BlenderProcess:
    """One Blender child, started on first use and kept for every scene after it; started
    again when it dies. Images come back as PNG files in a folder of its own (removed on
    close). Not thread-safe: one worker process, one job at a time."""

    def __init__(self, python: Path | None = None) -> None:
        self.python = Path(python) if python is not None else blender_python()
        self.folder = Path(tempfile.mkdtemp(prefix=SCRATCH_PREFIX))
        self.version = ""
        self._proc: subprocess.Popen[bytes] | None = None
        self._stderr: deque[str] = deque(maxlen=STDERR_LINES)
        self._drain: threading.Thread | None = None
        self._count = 0

    def _start(self) -> subprocess.Popen[bytes]:
        why = _probe(str(self.python))
        if why is not None:
            raise BlenderUnavailable(f"the cycles render backend needs Blender's Python: {why}; `make setup` makes "
                                     f"{DEFAULT_PYTHON.parent.parent.name}/ with bpy, or set {ENV}")
        proc = subprocess.Popen([str(self.python), "-I", "-u", str(SCRIPT)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, env=child_env(), cwd=self.folder)
        self._stderr.clear()
        self._drain = threading.Thread(target=self._read_stderr, args=(proc,), daemon=True)
        self._drain.start()
        hello = self._reply(proc)
        if not hello.get("ok"):
            proc.kill()
            raise RuntimeError(f"Blender did not start: {hello.get('error', '')}")
        self.version = str(hello.get("blender", ""))
        log.info("Blender %s started (%s)", self.version, self.python)
        return proc

    def _read_stderr(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            self._stderr.append(line.decode(errors="replace").rstrip())

    def _reply(self, proc: subprocess.Popen[bytes]) -> dict[str, Any]:
        assert proc.stdout is not None
        reply = _read(proc.stdout)
        if reply is None:
            code = proc.wait(timeout=30)
            if self._drain is not None:
                self._drain.join(timeout=5)
            tail = "\n".join(self._stderr)
            raise RuntimeError(f"Blender ({self.python}) exited with code {code} before it answered:\n{tail}")
        return reply

    def request(self, msg: dict[str, Any]) -> dict[str, Any]:
        """Send one request, wait for its answer; an answer with an error raises it."""
        if self._proc is None or self._proc.poll() is not None:
            self._proc = self._start()
        proc = self._proc
        assert proc.stdin is not None
        try:
            write_message(proc.stdin, msg)
            reply = self._reply(proc)
        except (OSError, RuntimeError):
            self._stop()
            raise
        if not reply.get("ok"):
            raise RuntimeError(f"Blender could not render: {reply.get('error', '')}")
        return reply

    def scratch(self, suffix: str = ".png") -> Path:
        """A fresh file name in this process's folder."""
        self._count += 1
        return self.folder / f"{self._count:08d}{suffix}"

    def _stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            try:
                assert proc.stdin is not None
                write_message(proc.stdin, {"op": "quit"})
                proc.stdin.close()
                proc.wait(timeout=10)
            except (OSError, ValueError, subprocess.TimeoutExpired):
                proc.kill()
                proc.wait()
        if self._drain is not None:  # it ends at the closed pipe's end of file
            self._drain.join(timeout=5)
        for f in (proc.stdin, proc.stdout, proc.stderr):
            if f is not None and not f.closed:
                f.close()

    def close(self) -> None:
        self._stop()
        shutil.rmtree(self.folder, ignore_errors=True)

    def __enter__(self) -> BlenderProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
