"""How often the studio's runner publishes, evaluates and saves, and with how many threads it
trains (:class:`RunnerOptions`; the studio's own options extend it)."""

from __future__ import annotations

import dataclasses
import os
import sys
import threading

from studio.trainer import CheckpointPolicy


@dataclasses.dataclass
class RunnerOptions:
    """How often the runner publishes and evaluates."""

    mesh_hz: float = 4.0
    """Mesh publications per second at most while training (the mesh method)."""
    mesh_every: int = 250
    """A radiance field's mesh (marching cubes) is extracted for the view every this many
    iterations, at completion and on request (0: not by iteration)."""
    eval_every: int = 100
    """Evaluate the held-out views every this many iterations (0: never)."""
    eval_duty: float = 0.1
    """... and at most this share of the wall time (1: by iteration only); it shares the cores
    with training (README, "Performance"). The last iteration's score always comes."""
    eval_nice: int = 10
    """Nice value of the evaluation thread on Linux (0: the same as training's): the held-out
    scores wait for idle time rather than take it from training or a local browser."""
    eval_resolution: int = 256
    """Long side in pixels of the held-out renders."""
    autostart: bool = True
    """Start training as soon as the runner starts (otherwise wait for :meth:`Runner.resume`)."""
    max_snapshot_age: float = 0.5
    """Renders reuse a model snapshot this many seconds old while training runs."""
    priority_wait: float = 1.0
    """A still view rendered right after the camera stops holds training back at most this long."""
    timing_window_seconds: float = 5.0
    """:meth:`Runner.timing_rows` averages stage times over this recent window."""
    train_threads: int = 0
    """Intra-op threads of the training thread on a CPU (0: all but one of the threads torch
    would use, at least one). The core left over serves the view: on 2 cores with one browser
    connected one training thread trained faster than two (README, "Performance")."""
    checkpoint_seconds: float = CheckpointPolicy.seconds
    """With an autosave folder: write the run folder (``studio.runfolder``, atomically) after each
    remesh, when training completes, and whenever this many seconds of training passed since
    the last write (0: not by time; a radiance field waits for its next mesh extraction)."""


def training_threads(requested: int, available: int) -> int:
    """Intra-op threads for the training thread: ``requested`` when positive, else
    ``available - 1`` (one core left to the view's threads and a local browser), at least 1."""
    if requested > 0:
        return int(requested)
    return max(1, int(available) - 1)


def lower_priority(nice: int) -> bool:
    """Raise the calling thread's nice value by ``nice`` (Linux: a thread has its own; elsewhere,
    or when refused, nothing changes). True when it was set."""
    if nice <= 0 or not sys.platform.startswith("linux"):
        return False
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + int(nice)))
    except (OSError, AttributeError):
        return False
    return True
