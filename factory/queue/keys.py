"""Zenoh key expressions of the wire protocol, all under factory/v1/<run>/."""

from __future__ import annotations

PREFIX = "factory/v1"
RESULT_BATCH = "_batch"  # result/_batch: a ResultBatch of several jobs (job ids never start with "_")


def claim(run: str, kind: str) -> str:
    return f"{PREFIX}/{run}/claim/{kind}"


def lease(run: str, job_id: str) -> str:
    return f"{PREFIX}/{run}/lease/{job_id}"


def result(run: str, job_id: str) -> str:
    return f"{PREFIX}/{run}/result/{job_id}"


def alive(run: str, kind: str, worker_id: str) -> str:
    return f"{PREFIX}/{run}/alive/{kind}/{worker_id}"


def status(run: str) -> str:
    return f"{PREFIX}/{run}/status"


def store_read(run: str, *parts: str) -> str:
    return "/".join([f"{PREFIX}/{run}/store/read", *parts])


def admin(run: str, verb: str) -> str:
    """admin/<verb>: run administration (admin/cancel), allowed to the admin role only."""
    return f"{PREFIX}/{run}/admin/{verb}"


def events(run: str, topic: str) -> str:
    return f"{PREFIX}/{run}/events/{topic}"


def last_segment(key: str) -> str:
    return str(key).rsplit("/", 1)[-1]
