"""The precision chooser (studio/precision.py): bfloat16 only where it is fast.

The capability checks are patched both ways and the probe's timings injected, so every branch
runs on every machine and no result depends on its speed; one test checks that the real,
unpatched decision follows the hardware check and the timings its own probe measured.
"""

from __future__ import annotations

import os

import pytest
import torch

from studio import precision as P
from studio.precision import PrecisionChoice, resolve_precision


_ISA_VARS = ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY")
# The limits this process started with: oneDNN and ATen read them once, at load, so they
# decide what bfloat16 really costs here, whatever a test sets later.
_STARTED_WITH = {v: os.environ[v] for v in _ISA_VARS if v in os.environ}


@pytest.fixture(autouse=True)
def fresh_cache(monkeypatch):
    monkeypatch.setattr(P, "_CACHE", {})
    for var in (*_ISA_VARS, "STUDIO_PRECISION"):
        monkeypatch.delenv(var, raising=False)


def _cpu(monkeypatch, amx: bool, avx512bf16: bool, probe=None):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512bf16)
    calls = []

    def fake_probe(device="cpu", rows=256, reps=3):
        calls.append(device)
        if probe is None:
            raise AssertionError("the timed probe should not run here")
        return probe

    monkeypatch.setattr(P, "bf16_probe", fake_probe)
    return calls


@pytest.mark.parametrize("amx,avx512bf16", [(True, False), (False, True), (True, True)])
def test_native_bf16_cpu_chooses_bf16_without_probing(monkeypatch, amx, avx512bf16):
    _cpu(monkeypatch, amx, avx512bf16, probe=None)
    c = resolve_precision("auto", "cpu")
    assert c.precision == "bf16" and c.requested == "auto"
    assert ("AMX" if amx else "AVX512-BF16") in c.reason


def test_cpu_without_native_bf16_probes_and_keeps_fp32_when_bf16_is_slower(monkeypatch):
    calls = _cpu(monkeypatch, False, False, probe=(0.002, 0.035))  # the AVX2 machine's figures
    c = resolve_precision("auto", "cpu")
    assert c.precision == "fp32"
    assert calls == [torch.device("cpu")]
    assert "no AMX or AVX512-BF16" in c.reason and "probe" in c.reason


def test_cpu_without_the_flags_takes_bf16_when_the_probe_finds_it_clearly_faster(monkeypatch):
    _cpu(monkeypatch, False, False, probe=(0.010, 0.004))
    assert resolve_precision("auto", "cpu").precision == "bf16"


def test_probe_needs_a_clear_margin(monkeypatch):
    _cpu(monkeypatch, False, False, probe=(0.010, 0.0095))  # 5 % faster: noise, not a reason
    assert resolve_precision("auto", "cpu").precision == "fp32"


@pytest.mark.parametrize("var,value", [("ONEDNN_MAX_CPU_ISA", "AVX2"), ("ONEDNN_MAX_CPU_ISA", "avx512_core"),
                                       ("DNNL_MAX_CPU_ISA", "AVX2"), ("ATEN_CPU_CAPABILITY", "avx2")])
def test_emulation_variables_override_the_cpuid_flags(monkeypatch, var, value):
    # _is_amx_tile_supported() reads CPUID and stays True under these variables
    monkeypatch.setenv(var, value)
    calls = _cpu(monkeypatch, True, True, probe=(0.002, 0.035))
    c = resolve_precision("auto", "cpu")
    assert c.precision == "fp32" and calls, c
    assert var in c.reason


@pytest.mark.parametrize("value", ["AVX512_CORE_AMX", "ALL", "avx512_core_bf16"])
def test_isa_limits_that_still_allow_bf16(monkeypatch, value):
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", value)
    _cpu(monkeypatch, True, False, probe=None)
    assert resolve_precision("auto", "cpu").precision == "bf16"


def test_forced_precisions_pass_through_and_bad_ones_are_refused(monkeypatch):
    _cpu(monkeypatch, False, False, probe=None)
    assert resolve_precision("bf16") == PrecisionChoice("bf16", "bf16", "forced")
    assert resolve_precision("fp32").precision == "fp32"
    with pytest.raises(ValueError, match="auto"):
        resolve_precision("fp16")


def test_decision_is_cached_per_device_type(monkeypatch):
    calls = _cpu(monkeypatch, False, False, probe=(0.002, 0.035))
    a, b = resolve_precision("auto"), resolve_precision("auto", torch.device("cpu"))
    assert a is b and len(calls) == 1


@pytest.mark.parametrize("capability,expected", [((8, 0), "bf16"), ((9, 0), "bf16"), ((7, 5), "fp32")])
def test_cuda_bf16_by_compute_capability(monkeypatch, capability, expected):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda d=None: capability)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda d=None: "Test GPU")
    c = resolve_precision("auto", "cuda")
    assert c.precision == expected and "Test GPU" in c.reason


@pytest.mark.parametrize("t32,t16,expected", [
    (0.012, 0.0099, "bf16"),  # 21 % faster: chosen
    (0.012, 0.0101, "fp32"),  # 19 % faster: within the margin, not a reason
    (0.010, 0.010, "fp32"),
    (0.002, 0.035, "fp32"),  # emulated (the AVX2 machine's figures): 17x slower
    (0.010, float("inf"), "fp32"),  # bfloat16 autocast does not run at all
])
def test_probe_decision_by_its_timings(monkeypatch, t32, t16, expected):
    """The probe's rule on injected timings: bfloat16 only when it beats float32 by the margin."""
    calls = _cpu(monkeypatch, False, False, probe=(t32, t16))
    c = resolve_precision("auto", "cpu")
    assert c.precision == expected and len(calls) == 1, c
    assert f"float32 {t32 * 1e3:.1f} ms, bfloat16 {t16 * 1e3:.1f} ms" in c.reason  # the timings it decided on


def test_real_decision_follows_the_hardware_check_and_the_probe_it_ran(monkeypatch):
    """On this machine, unpatched, with the ISA limits the process started with (oneDNN and ATen
    read them at load: on an AMX machine run with ``ONEDNN_MAX_CPU_ISA=AVX2`` CPUID still says
    AMX while bfloat16 is emulated): a CPU that computes bfloat16 natively gets it without a
    probe; any other takes what the rule says of the probe's own timings, which are recorded
    here, so the check is exact whatever this machine's speed."""
    for var, value in _STARTED_WITH.items():
        monkeypatch.setenv(var, value)
    seen: list[tuple[float, float]] = []
    real_probe = P.bf16_probe

    def recorded(*args, **kwargs):
        seen.append(real_probe(*args, **kwargs))
        return seen[-1]

    monkeypatch.setattr(P, "bf16_probe", recorded)
    native, why = P.cpu_bf16_native()
    c = resolve_precision("auto", "cpu")
    assert why in c.reason, c
    if native:
        assert c.precision == "bf16" and seen == [], (c, seen)
    else:
        assert len(seen) == 1, seen
        t32, t16 = seen[0]
        assert 0 < t32 < float("inf") and t16 > 0, seen[0]  # float32 always runs
        assert c.precision == ("bf16" if t16 * P._PROBE_MARGIN < t32 else "fp32"), (c, seen)
        assert f"float32 {t32 * 1e3:.1f} ms, bfloat16 {t16 * 1e3:.1f} ms" in c.reason


def test_session_and_run_folder_record_the_request_the_choice_and_the_reason(tmp_path, monkeypatch):
    import json

    from studio.data import load_dataset
    from studio.nds.config import preset, scale_iterations
    from studio.nds.session import ReconstructionSession
    from studio.runfolder import RunFolder, RunInfo, load_run
    from scene_utils import make_scene

    _cpu(monkeypatch, False, False, probe=(0.002, 0.035))
    ds = load_dataset(make_scene(tmp_path / "data", n_views=4, size=32)[0])
    cfg = scale_iterations(preset("default"), 2)
    logs: list[str] = []
    s = ReconstructionSession.from_dataset(ds, cfg, log=logs.append)
    assert s.precision == "fp32" and s.precision_choice.requested == "auto"
    assert any(m.startswith("precision fp32 (requested auto") for m in logs)
    s.step()
    RunFolder(tmp_path / "run").write_mesh_run(s, RunInfo("x"), state=False)
    rec = json.loads((tmp_path / "run" / "config.json").read_text())
    assert rec["precision"]["requested"] == "auto" and rec["precision"]["precision"] == "fp32"
    assert "probe" in rec["precision"]["reason"]
    assert load_run(tmp_path / "run").precision == "auto"
    # a run folder from before the choice was recorded stored "bf16" as a plain default
    del rec["precision"]
    rec["recon"]["optim"]["precision"] = "bf16"
    (tmp_path / "run" / "config.json").write_text(json.dumps(rec))
    assert load_run(tmp_path / "run").precision == "auto"


def test_studio_precision_environment_variable_sets_what_auto_means(monkeypatch):
    _cpu(monkeypatch, True, True, probe=None)
    monkeypatch.setenv("STUDIO_PRECISION", "fp32")
    c = resolve_precision("auto")
    assert c.precision == "fp32" and "STUDIO_PRECISION" in c.reason
    assert resolve_precision("bf16").precision == "bf16"  # a forced request still wins
    monkeypatch.setenv("STUDIO_PRECISION", "half")
    with pytest.raises(ValueError, match="STUDIO_PRECISION"):
        resolve_precision("auto")
