"""Which arithmetic the shader runs in: bfloat16 only where it is fast, float32 otherwise.

bfloat16 *works* on every x86 CPU PyTorch supports, but only CPUs with AVX512-BF16 or AMX
(Intel Cooper Lake / Sapphire Rapids and later, AMD Zen 4 and later) compute it natively; on
the others oneDNN emulates it, and a 2048^2 matmul takes 57.9 s in bfloat16 against 0.21 s in
float32 (an AVX2 AMD EPYC, torch 2.13). So "does it run" (the old ``bf16_supported``) is the
wrong question. :func:`resolve_precision` is the one place that answers the right one, and
everything that shades (training, polish, studio views, ``evaluate``, ``render``, benchmarks)
goes through it:

- ``"fp32"`` / ``"bf16"``: forced by the user (``--precision``, ``--set optim.precision=``).
- ``"auto"`` (the default): on CUDA, bfloat16 on GPUs with native bfloat16 (compute capability
  8.0 and later); on a CPU, bfloat16 where the CPU has AMX or AVX512-BF16 *and* oneDNN may use
  them (``ONEDNN_MAX_CPU_ISA`` / ``DNNL_MAX_CPU_ISA`` not set below ``AVX512_CORE_BF16``, and
  ``ATEN_CPU_CAPABILITY`` not set below ``avx512``: CPUID keeps reporting AMX under those
  variables, so the flags alone would lie); everywhere else a short timed probe (two
  256-wide layers, forward and backward, ~0.1-0.3 s once per process) picks bfloat16 only if
  it beats float32 by 20 %.

The decision is cached per device type for the process. ``STUDIO_PRECISION=bf16|fp32`` in the
environment makes "auto" mean that precision everywhere (to check a float32 machine's results
in bfloat16, or the reverse, e.g. ``STUDIO_PRECISION=bf16 python -m pytest``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Literal

import torch

__all__ = ["PrecisionChoice", "resolve_precision", "cpu_bf16_native", "bf16_probe", "cpu_description", "machine_line"]

# oneDNN ISA names in increasing order (oneDNN's `dnnl_cpu_isa_t`); bfloat16 dot products are
# native from AVX512_CORE_BF16 on (AVX2_VNNI_2 only converts).
_ONEDNN_ISAS = (
    "SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI",
    "AVX512_CORE_BF16", "AVX10_1_512", "AVX512_CORE_FP16", "AVX10_1_512_AMX", "AVX512_CORE_AMX",
    "AVX10_1_512_AMX_FP16", "AVX512_CORE_AMX_FP16",
)
_BF16_ISA = _ONEDNN_ISAS.index("AVX512_CORE_BF16")
_PROBE_MARGIN = 1.2  # bf16 must be this much faster than fp32 in the probe to be chosen


@dataclass(frozen=True)
class PrecisionChoice:
    """The outcome of :func:`resolve_precision`: what was asked, what is used, and why."""

    requested: str
    """"auto", "bf16" or "fp32"."""
    precision: Literal["bf16", "fp32"]
    """What the shader runs in."""
    reason: str
    """One line: why (the hardware check or the probe's timings)."""

    def __str__(self) -> str:
        return f"precision {self.precision} (requested {self.requested}: {self.reason})"

    def as_dict(self) -> dict[str, str]:
        return {"requested": self.requested, "precision": self.precision, "reason": self.reason}


def _isa_limit() -> str | None:
    """The ISA limit the environment puts on oneDNN / ATen below bfloat16, if any (a reason)."""
    for var in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"):
        v = os.environ.get(var, "").strip().upper()
        if v and v not in ("ALL", "DEFAULT"):
            if v not in _ONEDNN_ISAS or _ONEDNN_ISAS.index(v) < _BF16_ISA:
                return f"{var}={v} keeps oneDNN below AVX512_CORE_BF16"
    v = os.environ.get("ATEN_CPU_CAPABILITY", "").strip().lower()
    if v and v not in ("avx512", "avx512_bf16", "amx"):  # e.g. avx2, default
        return f"ATEN_CPU_CAPABILITY={v}"
    return None


def _cpu_bf16_flags() -> tuple[bool, bool]:
    """(AMX, AVX512-BF16) as torch reads them from CPUID (False where this torch cannot tell)."""
    amx = bool(getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)())
    avx512bf16 = bool(getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)())
    return amx, avx512bf16


def cpu_bf16_native() -> tuple[bool, str]:
    """Whether this CPU computes bfloat16 natively and may use it; and a reason."""
    amx, avx512bf16 = _cpu_bf16_flags()
    if not (amx or avx512bf16):
        return False, "no AMX or AVX512-BF16 on this CPU"
    limit = _isa_limit()
    have = "AMX" if amx else "AVX512-BF16"
    if limit is not None:
        return False, f"the CPU has {have} but {limit}"
    return True, f"native bfloat16 ({have})"


def bf16_probe(device: torch.device | str = "cpu", rows: int = 256, reps: int = 3) -> tuple[float, float]:
    """Best-of-``reps`` seconds of forward + backward of two 256-wide linear layers on ``rows``
    rows, in float32 and under bfloat16 autocast: (t_fp32, t_bf16); t_bf16 is inf where bfloat16
    autocast does not run at all."""
    dev = torch.device(device)
    g = torch.Generator().manual_seed(0)
    lin = torch.nn.Sequential(torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256)).to(dev)
    x = torch.randn(rows, 256, generator=g).to(dev)

    def once(bf16: bool) -> float:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t0 = time.perf_counter()
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            y = lin(x)
        y.float().square().mean().backward()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        return time.perf_counter() - t0

    out = []
    for bf16 in (False, True):
        try:
            once(bf16)  # warm-up: kernel selection
            out.append(min(once(bf16) for _ in range(reps)))
        except Exception:  # an unsupported build raises anything from RuntimeError to AttributeError
            out.append(float("inf"))
    return out[0], out[1]


_CACHE: dict[str, PrecisionChoice] = {}


def resolve_precision(requested: str = "auto", device: torch.device | str = "cpu") -> PrecisionChoice:
    """The shader precision for ``device``: ``requested`` when forced, else decided as the module
    docstring says. Raises ValueError for anything but "auto", "bf16", "fp32"."""
    if requested not in ("auto", "bf16", "fp32"):
        raise ValueError(f"precision must be 'auto', 'bf16' or 'fp32', got {requested!r}")
    if requested != "auto":
        return PrecisionChoice(requested, requested, "forced")  # type: ignore[arg-type]
    env = os.environ.get("STUDIO_PRECISION", "").strip().lower()
    if env in ("bf16", "fp32"):
        return PrecisionChoice("auto", env, f"STUDIO_PRECISION={env}")  # type: ignore[arg-type]
    if env and env != "auto":
        raise ValueError(f"STUDIO_PRECISION={env!r}: expected auto, bf16 or fp32")
    dev = torch.device(device)
    key = dev.type
    if key not in _CACHE:
        _CACHE[key] = _decide(dev)
    return _CACHE[key]


def _decide(dev: torch.device) -> PrecisionChoice:
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            return PrecisionChoice("auto", "fp32", "CUDA unavailable")
        major, minor = torch.cuda.get_device_capability(dev)
        name = torch.cuda.get_device_name(dev)
        if major >= 8:
            return PrecisionChoice("auto", "bf16", f"native bfloat16 on {name} (sm_{major}{minor})")
        return PrecisionChoice("auto", "fp32", f"no native bfloat16 on {name} (sm_{major}{minor})")
    why = ""
    if dev.type == "cpu":
        native, why = cpu_bf16_native()
        if native:
            return PrecisionChoice("auto", "bf16", why)
    t32, t16 = bf16_probe(dev)
    probe = f"probe: float32 {t32 * 1e3:.1f} ms, bfloat16 {t16 * 1e3:.1f} ms"
    choice = "bf16" if t16 * _PROBE_MARGIN < t32 else "fp32"
    return PrecisionChoice("auto", choice, f"{why}; {probe}" if why else probe)


def cpu_description() -> str:
    """One line on what a benchmark runs on: CPU model, ATen capability, AMX / AVX512-BF16,
    threads, OpenMP wait policy (for benchmark headers and ``reconstruct --profile``)."""
    model = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        import platform

        model = platform.processor() or platform.machine()
    cap = torch.backends.cpu.get_cpu_capability()
    amx, bf16 = _cpu_bf16_flags()
    limits = [f"{v}={os.environ[v]}" for v in ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS") if os.environ.get(v)]
    return (f"{model}, torch {torch.__version__} capability {cap}, AMX {'yes' if amx else 'no'}, "
            f"AVX512-BF16 {'yes' if bf16 else 'no'}, {torch.get_num_threads()} threads, "
            f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}"
            + (f", emulating: {' '.join(limits)}" if limits else ""))


def machine_line(device: torch.device | str = "cpu") -> str:
    """:func:`cpu_description` and what ``auto`` resolves to on ``device``: the first line every
    benchmark prints."""
    return f"{cpu_description()}; {resolve_precision('auto', device)}"
