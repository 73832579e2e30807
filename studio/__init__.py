"""Neural Deferred Shading studio: multi-view mesh reconstruction with a neural shader."""

import os
import sys
import time

# Idle OpenMP threads sleep instead of spinning, unless the user says otherwise. The studio runs
# the optimization, one render thread per browser and the web server in one process; with
# spinning (GNU OpenMP's default) every torch op waited on descheduled spinners whenever more
# threads than cores were busy: measured on the 2-core machines, a 148k-face rasterization took
# 4.5-6.5 s instead of 0.18 s with other work running. Must be set before torch loads libgomp,
# hence here. Single-process commands call :func:`spin_if_idle` before importing torch.
USER_WAIT_POLICY = os.environ.get("OMP_WAIT_POLICY")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"


def _busy_cores(seconds: float = 0.3) -> float:
    """Cores kept busy by the whole machine over ``seconds`` (from /proc/stat; else loadavg)."""
    try:

        def sample() -> tuple[int, int]:
            with open("/proc/stat") as f:
                v = [int(x) for x in f.readline().split()[1:]]
            idle = v[3] + (v[4] if len(v) > 4 else 0)  # idle + iowait
            return sum(v), idle

        t0, i0 = sample()
        time.sleep(seconds)
        t1, i1 = sample()
        n = os.cpu_count() or 1
        return n * (1.0 - (i1 - i0) / max(1, t1 - t0))
    except (OSError, ValueError, IndexError):
        return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("inf")


def spin_if_idle() -> str:
    """Let OpenMP threads spin (``OMP_WAIT_POLICY=ACTIVE``) when this process has the machine.

    For single-process compute commands (``reconstruct``, benchmarks). On an idle machine
    spinning is faster, because the many short parallel regions no longer pay a sleep/wake per
    thread; beside other busy processes it is many times slower (README, "Performance"), so it is only chosen when the machine is idle now (under a quarter of a core busy
    over 0.3 s), the user has not set ``OMP_WAIT_POLICY``, and torch is not loaded yet.
    Returns the policy in effect.
    """
    if USER_WAIT_POLICY is None and "torch" not in sys.modules and _busy_cores() < 0.25:
        os.environ["OMP_WAIT_POLICY"] = "ACTIVE"
    return os.environ["OMP_WAIT_POLICY"]
