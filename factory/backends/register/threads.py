"""The registration's threads: work that is independent item by item (candidate poses' fits and
climbs, the classes' clouds) mapped over a process-wide pool, the results in the items' order,
so that any number of threads gives the same answer (the work is split, never its sums). A
capture's objects, independent of each other too, are searched side by side on a second pool
(`each_object`): one object's work that holds the GIL (open3d's features, numpy) runs while
another's compiled work, free of it, fills the first pool."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

_POOLS: dict[tuple[str, int], ThreadPoolExecutor] = {}
WORK, OBJECTS = "register", "register-object"  # the two pools' names


def _pool(threads: int, name: str = WORK) -> ThreadPoolExecutor:
    if (name, threads) not in _POOLS:
        _POOLS[name, threads] = ThreadPoolExecutor(threads, thread_name_prefix=name)
    return _POOLS[name, threads]


def pmap(fn: Callable[[Any], Any], items: list[Any], threads: int, pool: str = WORK) -> list[Any]:
    """fn over items, in order; on a pool of `threads` threads when more than one (the search's
    compiled key and fits, ICP and k-d tree queries release the GIL)."""
    items = list(items)
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    return list(_pool(threads, pool).map(fn, items))


def started(fn: Callable[[Any], Any], items: list[Any], threads: int) -> Callable[[], list[Any]]:
    """fn over items started on the pool now (on one thread: when asked), and what gives their
    results in order: the caller goes on meanwhile with work that holds the GIL."""
    items = list(items)
    if threads <= 1 or not items:
        return lambda: [fn(x) for x in items]
    futures = [_pool(threads).submit(fn, x) for x in items]
    return lambda: [f.result() for f in futures]


def each_object(fn: Callable[[Any], Any], items: list[Any], threads: int) -> list[Any]:
    """fn over a capture's objects, in order; `threads` of them at a time when more than one, on
    a pool of their own (each object's own work goes to pmap's pool: sharing it, an object
    waiting for its part of the work could hold the thread that work needs)."""
    return pmap(fn, items, threads, OBJECTS)
