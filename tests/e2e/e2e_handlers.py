"""Handlers for end-to-end tests (loaded by workers through --handler KIND=module:function)."""

import os
import time
from typing import Any


def always_fails(job: Any, ctx: dict[str, Any]) -> bytes:
    raise RuntimeError(f"deliberate failure in {job.job_id} attempt {job.attempt}")


def naps(job: Any, ctx: dict[str, Any]) -> bytes:
    """Holds its job until the file that PHYSIM_TEST_RELEASE names exists (at most 60 s), so a test
    can cancel the run under it however slowly `factory cancel` starts, then returns nothing."""
    release = os.environ.get("PHYSIM_TEST_RELEASE", "")
    end = time.monotonic() + 60
    while time.monotonic() < end and not (release and os.path.exists(release)):
        time.sleep(0.05)
    return b""


def sleeps(job: Any, ctx: dict[str, Any]) -> bytes:
    time.sleep(120)
    return b""


def blinks(job: Any, ctx: dict[str, Any]) -> bytes:
    """A 2 ms job: short enough to be claimed in batches, so a stopping worker holds unstarted ones."""
    time.sleep(0.002)
    return b""
