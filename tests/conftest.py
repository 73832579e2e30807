import os
import threading
import time

# Before any test module imports torch (see studio/__init__.py for the measurement).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# Helpers for tests that wait on other threads or processes, imported as ``from conftest import
# ...``. They wait on conditions, never for a fixed time: a slow (or loaded) machine only makes
# them wait longer, and the deadlines are generous, so that no result depends on its speed.


def wait_until(cond, timeout: float = 60.0, every: float = 0.01, what: str | None = None) -> bool:
    """Poll ``cond()`` until it is true (returns True) or ``timeout`` seconds pass (raises
    AssertionError naming ``what``, or the condition). ``every`` is only the poll interval."""
    end = time.monotonic() + timeout
    while True:
        if cond():
            return True
        if time.monotonic() >= end:
            raise AssertionError(f"not within {timeout:g} s: {what or getattr(cond, '__name__', cond)}")
        time.sleep(every)


def holds_for(cond, seconds: float, every: float = 0.01) -> bool:
    """Whether ``cond()`` stays true for ``seconds`` (polled every ``every``). For checks that
    something does *not* happen (nothing trains while paused): a correct program passes it at
    any speed; only the program's bug can fail it, so the window bounds how long the test looks,
    not how fast the machine must be. Call it once what might legitimately still happen
    (a step in flight) is known to be over."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if not cond():
            return False
        time.sleep(every)
    return bool(cond())


class FakeClock:
    """A clock for code that takes decisions by time (``clock=`` arguments): it stands still
    until the test moves it (``advance``, ``set``), so those decisions are the same on every
    machine. Thread-safe; ``auto`` seconds are added after each reading (0: none)."""

    def __init__(self, start: float = 1000.0, auto: float = 0.0) -> None:
        self._t = float(start)
        self.auto = float(auto)
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            t = self._t
            self._t += self.auto
            return t

    def advance(self, seconds: float) -> float:
        with self._lock:
            self._t += float(seconds)
            return self._t

    def set(self, t: float) -> None:
        with self._lock:
            self._t = float(t)
