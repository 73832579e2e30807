"""The sessions' lock (studio.locks): re-entrant, and it knows when another thread waits."""

from __future__ import annotations

import threading

from net_utils import wait_until
from studio.locks import WaitAwareRLock


def test_the_lock_is_reentrant_and_counts_the_threads_waiting_for_it():
    lock = WaitAwareRLock()
    got = threading.Event()

    def other() -> None:
        with lock:
            got.set()

    with lock:
        with lock:  # the owner takes it again without blocking
            assert lock.waiting == 0
        t = threading.Thread(target=other)
        t.start()
        assert wait_until(lambda: lock.waiting == 1)  # blocked behind the owner
        assert not got.is_set()
        assert lock.acquire(blocking=False)  # the owner still re-enters
        lock.release()
    assert got.wait(10)
    t.join(10)
    assert lock.waiting == 0


def test_a_timed_acquire_gives_up_and_leaves_no_waiter_behind():
    lock = WaitAwareRLock()
    held, done = threading.Event(), threading.Event()

    def owner() -> None:
        with lock:
            held.set()
            done.wait(10)

    t = threading.Thread(target=owner)
    t.start()
    assert held.wait(10)
    assert lock.acquire(blocking=False) is False
    assert lock.acquire(timeout=0.05) is False
    assert lock.waiting == 0
    done.set()
    t.join(10)
    assert lock.acquire(timeout=10) is True
    lock.release()
