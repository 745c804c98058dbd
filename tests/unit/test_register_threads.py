"""The registration's thread pool (register/threads.py): results in the items' order whatever
the number of threads, work started ahead runs while its caller goes on, and objects searched
side by side each use the work pool without waiting on each other."""

from __future__ import annotations

import threading
import time

from factory.backends.register.threads import each_object, pmap, started


def test_results_come_in_the_items_order_on_any_number_of_threads():
    def slow_square(x: int) -> int:
        time.sleep(0.002 * (10 - x))  # the first items finish last on threads
        return x * x

    want = [x * x for x in range(10)]
    for threads in (1, 2, 4):
        assert pmap(slow_square, range(10), threads) == want
        assert started(slow_square, list(range(10)), threads)() == want
    assert pmap(slow_square, [], 2) == [] and started(slow_square, [], 2)() == []


def test_started_work_runs_while_the_caller_goes_on_and_one_thread_waits_to_be_asked():
    gate, ran = threading.Event(), []

    def job(x: int) -> int:
        ran.append(x)
        assert gate.wait(5.0)  # held until the caller has gone on
        return x

    done = started(job, [1, 2], 2)
    deadline = time.monotonic() + 5.0
    while len(ran) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sorted(ran) == [1, 2]  # both began on the pool before anyone asked for them
    gate.set()
    assert done() == [1, 2]
    ran.clear()
    lazy = started(lambda x: ran.append(x) or x, [3], 1)
    assert ran == [] and lazy() == [3] and ran == [3]  # on one thread: computed when asked, in the caller's thread


def test_objects_side_by_side_each_map_their_own_work_on_the_pool_in_order():
    """Two objects at a time, each mapping its work over the same pmap pool as the search
    does: no object's wait holds a thread its own work needs, and results keep their order."""
    both, seen = threading.Barrier(2, timeout=5.0), []

    def search(x: int) -> list[int]:
        if x < 2:
            both.wait()  # the first two objects really are searched at once
        seen.append(x)
        return pmap(lambda y: (time.sleep(0.001 * (5 - y)), x * 10 + y)[1], range(5), 2)

    got = each_object(search, list(range(5)), 2)
    assert got == [[x * 10 + y for y in range(5)] for x in range(5)]
    assert sorted(seen) == list(range(5))
    assert each_object(lambda x: x + 1, [1, 2], 1) == [2, 3]
