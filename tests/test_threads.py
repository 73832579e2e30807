"""The OpenMP wait-policy choice (studio.spin_if_idle): never overrides the user, never after
torch has loaded, and reads the machine's load sensibly."""

from __future__ import annotations

import os
import subprocess
import sys

import studio


def test_busy_cores_is_a_core_count():
    busy = studio._busy_cores(0.05)
    assert 0.0 <= busy <= (os.cpu_count() or 1) + 1e-6


def test_spin_if_idle_leaves_a_user_setting_and_a_loaded_torch_alone():
    import torch  # noqa: F401 - loaded: too late to change libgomp's policy

    before = os.environ["OMP_WAIT_POLICY"]
    assert studio.spin_if_idle() == before
    assert os.environ["OMP_WAIT_POLICY"] == before


def _policy_in_fresh_process(env_policy: str | None, busy: float) -> str:
    code = (
        "import studio; studio._busy_cores = lambda seconds=0.3: %r; print(studio.spin_if_idle())" % busy
    )
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if env_policy is not None:
        env["OMP_WAIT_POLICY"] = env_policy
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_spin_if_idle_spins_only_on_an_idle_machine_without_a_user_setting():
    assert _policy_in_fresh_process(None, 0.0) == "ACTIVE"
    assert _policy_in_fresh_process(None, 1.5) == "PASSIVE"  # another process is busy
    assert _policy_in_fresh_process("PASSIVE", 0.0) == "PASSIVE"  # the user's word wins
