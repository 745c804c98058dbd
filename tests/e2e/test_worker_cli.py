"""`factory worker -n N`: the parent passes SIGTERM on to its N worker processes (each finishes
its current job, then exits) and exits once they have."""

from __future__ import annotations

import signal
import subprocess
import sys

import psutil
from conftest import ROOT
from factory_helpers import env, free_endpoint, wait_for


def test_sigterm_reaches_every_worker_process():
    parent = subprocess.Popen([sys.executable, "-m", "factory.cli", "worker", "--connect", free_endpoint(), "-n", "2", "--kinds", "noop"],
                              cwd=ROOT, env=env(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        proc = psutil.Process(parent.pid)
        def workers() -> list:  # type: ignore[type-arg]
            kids = [c for c in proc.children() if "spawn_main" in " ".join(c.cmdline())]
            return kids if len(kids) == 2 else []

        children = wait_for(workers, 60, "two worker processes")
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(timeout=30) == 0, parent.stderr.read()[-2000:]
        gone, alive = psutil.wait_procs(children, timeout=10)
        assert not alive and len(gone) == 2
    finally:
        if parent.poll() is None:
            parent.kill()
