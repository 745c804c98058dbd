"""Handlers for end-to-end tests (loaded by workers through --handler KIND=module:function)."""

from typing import Any


def always_fails(job: Any, ctx: dict[str, Any]) -> bytes:
    raise RuntimeError(f"deliberate failure in {job.job_id} attempt {job.attempt}")
