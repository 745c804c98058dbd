"""Handlers for end-to-end tests (loaded by workers through --handler KIND=module:function)."""

import time
from typing import Any


def always_fails(job: Any, ctx: dict[str, Any]) -> bytes:
    raise RuntimeError(f"deliberate failure in {job.job_id} attempt {job.attempt}")


def naps(job: Any, ctx: dict[str, Any]) -> bytes:
    """Holds its job for 8 s (long enough to cancel the run under it, with `factory cancel` starting
    on a loaded machine), then returns nothing."""
    time.sleep(8)
    return b""


def sleeps(job: Any, ctx: dict[str, Any]) -> bytes:
    time.sleep(120)
    return b""


def blinks(job: Any, ctx: dict[str, Any]) -> bytes:
    """A 2 ms job: short enough to be claimed in batches, so a stopping worker holds unstarted ones."""
    time.sleep(0.002)
    return b""
