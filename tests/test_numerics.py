"""CPU element-wise math stays accurate in every process (the MKL VML start-up race, studio.numerics)."""

import json
import os
import subprocess
import sys

import pytest

# A fresh process: import studio the way every pipeline does, then make the first *parallel*
# calls of several VML-backed functions (1M elements: both intra-op threads take a chunk) right
# after a matmul, the pattern that left one thread inaccurate in about 1 process in 4-10.
# Scored against float64 numpy, an independent reference.
_CHILD = r"""
import json
import numpy as np
import studio.cameras  # noqa: F401  (pulls in studio.numerics)
import torch
assert torch.get_num_threads() >= 2
g = torch.Generator().manual_seed(1)
A = torch.rand(4096, 256, generator=g) * 3 + 0.1
_ = A @ torch.randn(256, 256, generator=g)
worst = {}
for name in ("sin", "sqrt", "cos", "exp", "log", "tanh"):
    y = getattr(torch, name)(A).numpy().astype(np.float64)
    ref = getattr(np, name)(A.numpy().astype(np.float64))
    worst[name] = float((np.abs(y - ref) / np.maximum(np.abs(ref), 1e-3)).max())
print(json.dumps(worst))
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="the race needs two intra-op threads")
def test_vml_functions_are_accurate_in_fresh_processes():
    env = {**os.environ, "OMP_WAIT_POLICY": "ACTIVE"}
    for run in range(8):  # without the guard, 8 processes caught it with probability ~0.6-0.9
        r = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, env=env, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        worst = json.loads(r.stdout.strip().splitlines()[-1])
        bad = {k: v for k, v in worst.items() if v > 1e-6}  # float32 functions are within ~1 ulp (6e-8)
        assert not bad, f"process {run}: relative errors {bad} (one intra-op thread computed inaccurately)"
