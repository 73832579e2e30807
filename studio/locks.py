"""The sessions' lock: re-entrant, and it knows whether another thread waits for it.

The studio's training thread holds ``session.lock`` for one step at a time and takes it again
at once. A lock released and re-acquired by the same thread is rarely handed over, so the
thread used to sleep 2 ms after every step to let GUI callbacks, snapshots and the held-out
evaluation in: ~5 % of its time at ~20 steps a second. With :class:`WaitAwareRLock` it yields
only when someone is waiting (``lock.waiting``).
"""

from __future__ import annotations

import threading

__all__ = ["WaitAwareRLock"]


class WaitAwareRLock:
    """A ``threading.RLock`` (``with``, ``acquire``, ``release``) that counts the threads
    blocked in :meth:`acquire` (``waiting``)."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._count = threading.Lock()
        self.waiting = 0
        """Threads blocked in ``acquire`` right now (read without a lock: a hint)."""

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        if self._lock.acquire(blocking=False):  # free, or this thread's already
            return True
        if not blocking:
            return False
        with self._count:
            self.waiting += 1
        try:
            return self._lock.acquire(True, timeout)
        finally:
            with self._count:
                self.waiting -= 1

    def release(self) -> None:
        self._lock.release()

    def __enter__(self) -> bool:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
