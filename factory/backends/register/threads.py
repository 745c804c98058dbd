"""The registration's threads: work that is independent item by item (candidate poses' fits and
climbs, the classes' clouds) mapped over a process-wide pool, the results in the items' order,
so that any number of threads gives the same answer (the work is split, never its sums)."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

_POOLS: dict[int, ThreadPoolExecutor] = {}


def _pool(threads: int) -> ThreadPoolExecutor:
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="register")
    return _POOLS[threads]


def pmap(fn: Callable[[Any], Any], items: list[Any], threads: int) -> list[Any]:
    """fn over items, in order; on a pool of `threads` threads when more than one (the search's
    compiled key and fits, ICP and k-d tree queries release the GIL)."""
    items = list(items)
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    return list(_pool(threads).map(fn, items))


def started(fn: Callable[[Any], Any], items: list[Any], threads: int) -> Callable[[], list[Any]]:
    """fn over items started on the pool now (on one thread: when asked), and what gives their
    results in order: the caller goes on meanwhile with work that holds the GIL."""
    items = list(items)
    if threads <= 1 or not items:
        return lambda: [fn(x) for x in items]
    futures = [_pool(threads).submit(fn, x) for x in items]
    return lambda: [f.result() for f in futures]
