"""A guard for CPU numerics: initialize MKL's vector math (VML) from one thread at import.

On x86 builds of PyTorch, ``torch.sin``, ``sqrt``, ``exp`` and about fifteen other element-wise
functions run through MKL VML (``at::vml``) in 2048-element chunks spread over the intra-op
OpenMP threads. When the first VML call of a process is such a parallel call, the two threads
race in MKL's lazy set-up and, in some processes, one of them keeps computing with a far less
accurate variant for the rest of the process. Measured on the 2-core machines (torch 2.13.0,
MKL 2024.2), a [4096, 256] float32 ``torch.sin`` after one matmul, as a fresh process: in 10 of
40 processes half the output (exactly one thread's chunk) was off by 400-2500 ulp (relative
error ~1e-4 against float64 numpy); ``torch.sqrt`` showed 3.3e-4 in 1 of 12. The results then
depend on the process, which made training runs differ in the 5th digit after a few
iterations (the kill-and-resume test failed on CI this way). One call of each function on a
tiny tensor from a single thread, before any parallel call, prevents it: 0 of 40 processes
were off afterwards (``tests/test_numerics.py`` checks this in fresh processes).

Imported for its side effect by the modules every pipeline goes through (cameras, shader,
rasterizer, geometry, losses, metrics); Python runs it once per process; :func:`warm_up_vml`
costs ~1 ms and is harmless to call again.
"""

from __future__ import annotations

import torch

_VML_FUNCTIONS = (
    "abs", "acos", "asin", "atan", "cos", "cosh", "erf", "erfc", "erfinv", "exp", "expm1", "log",
    "log10", "log1p", "log2", "sin", "sinh", "sqrt", "rsqrt", "tan", "tanh", "trunc", "sigmoid",
)  # fmt: skip


def warm_up_vml() -> None:
    """Call every VML-backed element-wise function once, single-threaded, in float32 and float64."""
    with torch.no_grad():
        for dtype in (torch.float32, torch.float64):
            x = torch.full((16,), 0.5, dtype=dtype)  # small: runs in this thread only
            for name in _VML_FUNCTIONS:
                getattr(torch, name)(x)


warm_up_vml()
