"""The registration's thread pool (register/threads.py): results in the items' order whatever
the number of threads, and work started ahead runs while its caller goes on."""

from __future__ import annotations

import threading
import time

from factory.backends.register.threads import pmap, started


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
