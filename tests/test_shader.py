"""Tests of the NDS neural shader, its precision helper and its checkpoints."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
from torch import nn

from studio.nds import shader as shader_mod
from studio.nds.shader import (
    GaussianFourierFeatures,
    NeuralShader,
    PositionalEncoding,
    ShaderConfig,
    Sine,
    bf16_supported,
    load_shader,
    read_shader_checkpoint,
    save_shader,
    shade,
)


def _inputs(P: int, seed: int = 0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(P, 3, generator=g, dtype=dtype) * 2 - 1
    nrm = torch.nn.functional.normalize(torch.randn(P, 3, generator=g, dtype=dtype), dim=1)
    view = torch.nn.functional.normalize(torch.randn(P, 3, generator=g, dtype=dtype), dim=1)
    return pos, nrm, view


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


# ----------------------------------------------------------------------------------------------
# Architecture


def test_nds_architecture_layer_shapes_and_parameter_count():
    s = NeuralShader()
    shapes = [tuple(l.weight.shape) for l in _linears(s.positional)]
    assert shapes == [(256, 27), (256, 256), (256, 256), (256, 256), (256, 256)]
    shapes = [tuple(l.weight.shape) for l in _linears(s.head)]
    assert shapes == [(128, 262), (128, 128), (3, 128)]
    # Counted by hand: weights + biases of each layer.
    expected = (
        (27 * 256 + 256)  # 7,168   encoding -> 256
        + 3 * (256 * 256 + 256)  # 197,376 three hidden 256 -> 256
        + (256 * 256 + 256)  # 65,792  256 -> h (linear)
        + (262 * 128 + 128)  # 33,664  [h, n, v] -> 128
        + (128 * 128 + 128)  # 16,512
        + (128 * 3 + 3)  # 387     -> rgb
    )
    assert expected == 320_899
    assert sum(p.numel() for p in s.parameters()) == expected
    # The encoding has no trainable parameters.
    assert sum(p.numel() for p in s.encoding.parameters()) == 0


def test_nds_activation_layout():
    s = NeuralShader()
    kinds = [type(m).__name__ for m in s.positional]
    # 27->256 ReLU, 3 x (256->256 ReLU), 256->256 linear (no activation on h).
    assert kinds == ["Linear", "ReLU"] * 4 + ["Linear"]
    kinds = [type(m).__name__ for m in s.head]
    assert kinds == ["Linear", "ReLU", "Linear", "ReLU", "Linear", "Sigmoid"]


def test_without_the_linear_output_the_shader_is_the_nds_function_with_the_two_maps_merged():
    # NDS's h = W_h a + b_h feeds the head's first layer W_1 [h, n, v] + b_1: one linear map,
    # W_1h W_h a + W_1r [n, v] + (W_1h b_h + b_1). A shader without the linear output layer,
    # given those merged weights, must compute NDS's colours exactly (float64).
    torch.manual_seed(0)
    nds = NeuralShader(ShaderConfig(hidden_features=32, hidden_layers=2, head_features=16)).double()
    merged = NeuralShader(ShaderConfig(hidden_features=32, hidden_layers=2, head_features=16, linear_output=False)).double()
    pos_n, pos_m = _linears(nds.positional), _linears(merged.positional)
    assert [tuple(l.weight.shape) for l in pos_m] == [(32, 27), (32, 32), (32, 32)]
    assert [type(m).__name__ for m in merged.positional] == ["Linear", "ReLU"] * 3
    head_n, head_m = _linears(nds.head), _linears(merged.head)
    with torch.no_grad():
        for a, b in zip(pos_m, pos_n[:-1]):
            a.weight.copy_(b.weight)
            a.bias.copy_(b.bias)
        Wh, bh, W1 = pos_n[-1].weight, pos_n[-1].bias, head_n[0].weight
        head_m[0].weight.copy_(torch.cat([W1[:, :32] @ Wh, W1[:, 32:]], 1))
        head_m[0].bias.copy_(W1[:, :32] @ bh + head_n[0].bias)
        for a, b in zip(head_m[1:], head_n[1:]):
            a.weight.copy_(b.weight)
            a.bias.copy_(b.bias)
        # Random biases, so that the merged bias term is exercised too.
        pos_n[-1].bias.normal_()
        head_m[0].bias.copy_(W1[:, :32] @ pos_n[-1].bias + head_n[0].bias)
    x = torch.rand(50, 3, dtype=torch.float64) * 2 - 1
    n = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=-1)
    v = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=-1)
    torch.testing.assert_close(merged(x, n, v), nds(x, n, v), rtol=1e-12, atol=1e-12)
    # One width x width layer fewer.
    assert sum(p.numel() for p in nds.parameters()) - sum(p.numel() for p in merged.parameters()) == 32 * 32 + 32


def test_relu_init_is_kaiming_normal_with_zero_bias():
    torch.manual_seed(0)
    s = NeuralShader()
    for lin in _linears(s):
        assert torch.count_nonzero(lin.bias) == 0
    w = _linears(s.positional)[1].weight  # 256 x 256 = 65,536 samples
    expected_std = math.sqrt(2.0 / 256)
    assert abs(w.std().item() / expected_std - 1) < 0.03
    assert abs(w.mean().item()) < 0.05 * expected_std


def test_positional_encoding_exact_values():
    x = torch.tensor([[0.1, -0.5, 0.7]], dtype=torch.float64)
    enc = PositionalEncoding(4)
    assert enc.out_features == 27
    got = enc(x)[0].tolist()
    expected = [0.1, -0.5, 0.7]
    for f in (1.0, 2.0, 4.0, 8.0):  # no pi factor
        expected += [math.sin(f * 0.1), math.sin(f * -0.5), math.sin(f * 0.7)]
        expected += [math.cos(f * 0.1), math.cos(f * -0.5), math.cos(f * 0.7)]
    assert len(got) == 27
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_forward_shape_range_and_default_encoding_dims():
    s = NeuralShader()
    assert s.encoding.out_features == 27
    rgb = s(*_inputs(500))
    assert rgb.shape == (500, 3) and rgb.dtype == torch.float32
    assert bool(((rgb > 0) & (rgb < 1)).all())
    # The shader depends on every input: changing normals or view changes the colour.
    pos, nrm, view = _inputs(500)
    assert not torch.allclose(s(pos, nrm, view), s(pos, -nrm, view))
    assert not torch.allclose(s(pos, nrm, view), s(pos, nrm, -view))


def test_forward_rejects_bad_shapes():
    s = NeuralShader()
    pos, nrm, view = _inputs(10)
    with pytest.raises(AssertionError):
        s(pos, nrm[:5], view)
    with pytest.raises(AssertionError):
        s(pos[:, :2], nrm, view)


def test_gradients_reach_inputs_and_weights():
    s = NeuralShader()
    pos, nrm, view = (t.requires_grad_() for t in _inputs(64))
    s(pos, nrm, view).sum().backward()
    for t in (pos, nrm, view):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    for name, p in s.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert _linears(s.positional)[0].weight.grad.abs().sum() > 0


@pytest.mark.parametrize("encoding", ["positional", "gaussian", "none"])
@pytest.mark.parametrize("activation", ["relu", "siren"])
def test_gradcheck_float64_small(encoding, activation):
    torch.manual_seed(0)
    cfg = ShaderConfig(encoding=encoding, activation=activation, gaussian_features=4,
                       gaussian_scale=1.0, hidden_features=6, hidden_layers=1, head_features=5)
    s = NeuralShader(cfg).double()
    inputs = tuple(t.requires_grad_() for t in _inputs(4, dtype=torch.float64))
    assert torch.autograd.gradcheck(s, inputs, eps=1e-6, atol=1e-5)


def test_siren_variant_runs_with_siren_init():
    torch.manual_seed(0)
    s = NeuralShader(ShaderConfig(activation="siren"))
    assert any(isinstance(m, Sine) and m.omega == 30.0 for m in s.modules())
    assert not any(isinstance(m, nn.ReLU) for m in s.modules())
    lins = _linears(s.positional)
    # First layer of each sub-network: U(-1/n, 1/n); others: U(-sqrt(6/n)/w0, sqrt(6/n)/w0).
    assert lins[0].weight.abs().max() <= 1 / 27
    assert lins[0].weight.abs().max() > 0.9 / 27
    bound = math.sqrt(6 / 256) / 30
    for lin in lins[1:]:
        assert lin.weight.abs().max() <= bound
        assert lin.weight.abs().max() > 0.9 * bound
    assert _linears(s.head)[0].weight.abs().max() <= 1 / 262
    pos, nrm, view = (t.requires_grad_() for t in _inputs(256))
    rgb = s(pos, nrm, view)
    assert bool(((rgb > 0) & (rgb < 1)).all())
    rgb.sum().backward()
    assert torch.isfinite(pos.grad).all() and pos.grad.abs().sum() > 0


def test_gaussian_variant_dims_and_values():
    torch.manual_seed(0)
    s = NeuralShader(ShaderConfig(encoding="gaussian"))
    assert isinstance(s.encoding, GaussianFourierFeatures)
    assert s.encoding.B.shape == (3, 128)
    assert abs(s.encoding.B.std().item() / 4.0 - 1) < 0.15
    assert tuple(_linears(s.positional)[0].weight.shape) == (256, 256)
    assert "encoding.B" in s.state_dict()
    # Encoding values against the formula, by hand for one point and one frequency column.
    x = torch.tensor([[0.3, -0.2, 0.9]])
    feat = s.encoding(x)[0]
    B = s.encoding.B
    phase = 2 * math.pi * sum(x[0, i].item() * B[i, 5].item() for i in range(3))
    assert feat[5].item() == pytest.approx(math.sin(phase), abs=1e-4)
    assert feat[128 + 5].item() == pytest.approx(math.cos(phase), abs=1e-4)
    rgb = s(*_inputs(100))
    assert rgb.shape == (100, 3) and bool(((rgb > 0) & (rgb < 1)).all())


def test_no_encoding_variant():
    s = NeuralShader(ShaderConfig(encoding="none"))
    assert tuple(_linears(s.positional)[0].weight.shape) == (256, 3)
    assert s(*_inputs(10)).shape == (10, 3)


def test_config_rejects_unknown_choices():
    with pytest.raises(ValueError):
        ShaderConfig(encoding="hash")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        ShaderConfig(activation="tanh")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------
# Precision


def test_shade_fp32_equals_forward():
    s = NeuralShader()
    inputs = _inputs(100)
    assert torch.equal(shade(s, *inputs, precision="fp32"), s(*inputs))
    with pytest.raises(ValueError):
        shade(s, *inputs, precision="fp16")  # type: ignore[arg-type]


@pytest.mark.skipif(not bf16_supported("cpu"), reason="bfloat16 autocast unsupported on this CPU")
def test_bf16_close_to_fp32_and_differentiable():
    torch.manual_seed(0)
    s = NeuralShader()
    pos, nrm, view = _inputs(2000)
    ref = shade(s, pos, nrm, view, precision="fp32")
    pos = pos.requires_grad_()
    out = shade(s, pos, nrm, view, precision="bf16")
    assert out.dtype == torch.float32 and out.shape == ref.shape
    err = (out - ref).abs()
    assert err.max().item() < 0.05 and err.mean().item() < 0.01
    assert not torch.equal(out, ref)  # it really ran in reduced precision
    out.sum().backward()
    assert torch.isfinite(pos.grad).all() and pos.grad.abs().sum() > 0
    assert all(p.grad.dtype == torch.float32 for p in s.parameters())


def test_bf16_falls_back_to_fp32_with_a_warning(monkeypatch):
    monkeypatch.setitem(shader_mod._BF16_SUPPORT, "cpu", False)
    monkeypatch.setattr(shader_mod, "_BF16_WARNED", set())
    s = NeuralShader()
    inputs = _inputs(50)
    with pytest.warns(UserWarning, match="bfloat16"):
        out = shade(s, *inputs, precision="bf16")
    assert torch.equal(out, s(*inputs))


# ----------------------------------------------------------------------------------------------
# Checkpoints


@pytest.mark.parametrize("encoding", ["positional", "gaussian"])
def test_checkpoint_round_trip_needs_only_the_path(tmp_path, encoding):
    torch.manual_seed(1)
    cfg = ShaderConfig(encoding=encoding, hidden_features=64, hidden_layers=2)
    s = NeuralShader(cfg)
    # Move weights away from their init so a fresh shader could not match by chance.
    with torch.no_grad():
        for p in s.parameters():
            p.add_(0.01 * torch.randn_like(p))
    path = tmp_path / "ckpt" / "shader.pt"
    extra = {"iteration": 1500, "bbox": torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), "note": "owl"}
    assert save_shader(s, path, extra=extra) == path
    assert os.listdir(path.parent) == ["shader.pt"]  # no temp file left behind

    torch.manual_seed(999)  # a different RNG state must not matter (B is stored)
    loaded = load_shader(path)
    assert loaded.config == cfg
    assert not loaded.training
    inputs = _inputs(300)
    with torch.no_grad():
        assert torch.equal(loaded(*inputs), s(*inputs))
    data = read_shader_checkpoint(str(path))
    assert data["format"] == "studio-shader" and data["version"] == 1
    assert data["extra"]["iteration"] == 1500 and data["extra"]["note"] == "owl"
    assert torch.equal(data["extra"]["bbox"], extra["bbox"])


def test_checkpoint_overwrite_is_atomic_replace(tmp_path):
    path = tmp_path / "shader.pt"
    a, b = NeuralShader(ShaderConfig(hidden_features=16)), NeuralShader(ShaderConfig(hidden_features=32))
    save_shader(a, path)
    save_shader(b, path)
    assert load_shader(path).config.hidden_features == 32
    assert sorted(os.listdir(tmp_path)) == ["shader.pt"]


def test_save_rejects_extras_that_cannot_be_loaded_safely(tmp_path):
    s = NeuralShader(ShaderConfig(hidden_features=8))
    with pytest.raises(TypeError, match="numpy"):
        save_shader(s, tmp_path / "x.pt", extra={"bbox": np.zeros(3)})
    assert not (tmp_path / "x.pt").exists()


def test_truncated_checkpoint_is_a_value_error_naming_the_file(tmp_path):
    path = tmp_path / "truncated_shader.pt"
    save_shader(NeuralShader(ShaderConfig(hidden_features=16)), path)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="truncated_shader.pt"):
        load_shader(path)


def test_foreign_files_are_value_errors_naming_the_file(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("this is not a checkpoint\n")
    with pytest.raises(ValueError, match="notes.txt"):
        load_shader(text)

    other = tmp_path / "other_model.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, other)
    with pytest.raises(ValueError, match="other_model.pt"):
        load_shader(other)

    newer = tmp_path / "newer.pt"
    torch.save({"format": "studio-shader", "version": 99, "config": {}, "state_dict": {}}, newer)
    with pytest.raises(ValueError, match="newer.pt"):
        load_shader(newer)

    mismatched = tmp_path / "mismatched.pt"
    save_shader(NeuralShader(ShaderConfig(hidden_features=16)), mismatched)
    data = torch.load(mismatched, weights_only=True)
    data["config"]["hidden_features"] = 32
    torch.save(data, mismatched)
    with pytest.raises(ValueError, match="mismatched.pt"):
        load_shader(mismatched)


def test_missing_checkpoint_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="absent.pt"):
        load_shader(tmp_path / "absent.pt")


def test_bf16_shading_sees_few_shapes_and_matches_per_point_results():
    """Any point count goes through at most 9 distinct row counts (oneDNN caches kernels per
    shape: unbounded shapes meant unbounded memory), and chunking/padding changes no row."""
    from studio.nds.shader import _BUCKET, _CHUNK, bf16_supported

    if not bf16_supported("cpu"):
        pytest.skip("no bfloat16 autocast on this CPU")
    torch.manual_seed(0)
    sh = NeuralShader().eval()
    seen: set[int] = set()
    first = next(m for m in sh.modules() if isinstance(m, torch.nn.Linear))
    first.register_forward_hook(lambda m, i, o: seen.add(i[0].shape[0]))
    x = torch.rand(70_000, 3) * 2 - 1
    n = torch.nn.functional.normalize(torch.randn(70_000, 3), dim=-1)
    v = torch.nn.functional.normalize(torch.randn(70_000, 3), dim=-1)
    with torch.no_grad():
        for P in [1, 777, 2048, 2049, 16_383, 16_385, 40_000, 70_000]:
            out = shade(sh, x[:P], n[:P], v[:P], "bf16")
            assert out.shape == (P, 3) and out.dtype == torch.float32
        ref = shade(sh, x[:2048], n[:2048], v[:2048], "bf16")  # one exact bucket, no padding
        big = shade(sh, x[:40_000], n[:40_000], v[:40_000], "bf16")[:2048]
        assert torch.allclose(ref, big, atol=2e-2), (ref - big).abs().max()
        full = shade(sh, x[:2048], n[:2048], v[:2048], "fp32")
        assert (ref - full).abs().mean() < 1e-2
    assert seen <= {_CHUNK} | {_BUCKET * k for k in range(1, _CHUNK // _BUCKET + 1)}, sorted(seen)
    assert len(seen) <= _CHUNK // _BUCKET + 1
