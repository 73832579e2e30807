"""The neural shader of Neural Deferred Shading (NDS, Worchel et al. CVPR 2022).

The shader colours G-buffer samples: ``rgb = f(encode(position), normal, view_dir)``. Its
architecture follows the paper and its public implementation (``nds/modules/neuralshader.py``):

    encode(position)                 27 dims (positional encoding, frequencies 1, 2, 4, 8)
    -> 256 ReLU -> 3 x (256 ReLU)    "positional" part
    -> 256 linear                    h (``ShaderConfig.linear_output``; without it h is the last ReLU layer)
    [h, normal, view_dir]            262 dims
    -> 128 ReLU -> 128 ReLU -> 3 sigmoid

NDS's shader bakes the lighting into the object: right for a lab capture, wrong for a
satellite whose sun stays fixed in inertial space while the satellite tumbles (in the object's
frame the light moves from view to view). With ``ShaderConfig.light_input`` the colour head also
sees the light: ``[h, normal, view_dir, light_dir]`` (265 dims), ``light_dir`` the unit vector
towards the (directional) light. Optionally (``light_cosines``) also ``n.l``, the cosine of the
unit normal with it (Lambert), and ``r.l``, that of the mirrored view direction (Phong).

Positions are in the normalized scene cube [-1, 1]^3 (the caller normalizes them); ``normal``
is the interpolated vertex normal (not renormalized, as in NDS) and ``view_dir`` the unit vector
from the surface point to the camera centre, both in world axes.

A trained shader is written with :func:`save_shader` to a self-describing checkpoint that
:func:`load_shader` reads back with nothing but the path (NDS users asked to use the trained
shader outside the viewer).
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor, nn

import studio.numerics  # noqa: F401  (MKL VML set up from one thread; see the module)
from studio.checkpoint import atomic_torch_save, check_plain
from studio.precision import resolve_precision

__all__ = [
    "ShaderConfig",
    "NeuralShader",
    "PositionalEncoding",
    "GaussianFourierFeatures",
    "Sine",
    "light_features",
    "bf16_supported",
    "shade",
    "save_shader",
    "load_shader",
    "read_shader_checkpoint",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
]


@dataclass(frozen=True)
class ShaderConfig:
    """Architecture of the neural shader; the defaults are the published NDS shader."""

    encoding: Literal["positional", "gaussian", "none"] = "positional"
    """Encoding of the position: NeRF-style positional encoding (NDS default), Gaussian random
    Fourier features (Tancik et al. 2020), or the raw position."""
    num_frequencies: int = 4
    """Positional encoding: number of octaves; frequencies are 1, 2, ..., 2^(n-1) with no pi
    factor, sin and cos of each, input kept (3 + 6 n dims; 27 for n = 4)."""
    gaussian_features: int = 128
    """Gaussian encoding: number of random frequencies (the encoding has twice as many dims)."""
    gaussian_scale: float = 4.0
    """Gaussian encoding: standard deviation of the random frequencies."""
    hidden_features: int = 256
    """Width of the positional part of the MLP (and of its output h)."""
    hidden_layers: int = 3
    """Number of hidden width-to-width layers after the first layer of the positional part
    (NDS supplementary Fig. 4: 3 x 256 is the best compromise)."""
    linear_output: bool = True
    """NDS: the positional part ends in a linear layer, ``h = W a + b`` (``a`` its last ReLU
    layer's output), whose result the head's first layer multiplies by its own matrix. False
    drops that layer (``h = a``): two linear maps in a row are one, so the shader represents
    the same functions with one width x width product fewer per point (-16 % of the
    multiply-adds at width 128), though Adam's steps on the factored pair differ."""
    head_features: int = 128
    """Width of the colour head that sees [h, normal, view_dir]."""
    head_layers: int = 2
    """Number of activated layers in the colour head before the final 3-channel sigmoid."""
    activation: Literal["relu", "siren"] = "relu"
    """Hidden activation: ReLU with Kaiming-normal init and zero bias, or SIREN (sin(w0 x) with
    the SIREN init; NDS supplementary Sec. 5: needs a shader lr of 1e-4 instead of 1e-3)."""
    siren_omega: float = 30.0
    """SIREN frequency w0 (30 as in Sitzmann et al. 2020 and NDS)."""
    light_input: bool = False
    """Condition the colour head on each view's light direction (not in NDS; for scenes lit by
    a directional light that moves relative to the object, e.g. a tumbling satellite in
    sunlight). Then every call needs ``light_dir``."""
    light_cosines: bool = False
    """With ``light_input``: also give the head the Lambert and Phong cosines ``n.l`` and ``r.l``.
    Off by default: on the procedural satellite they made the shading gradient bend the thin
    solar arrays into crumpled slabs (held-out IoU 0.949 with, 0.975 without)."""

    def __post_init__(self) -> None:
        if self.encoding not in ("positional", "gaussian", "none"):
            raise ValueError(f"unknown shader encoding {self.encoding!r}")
        if self.activation not in ("relu", "siren"):
            raise ValueError(f"unknown shader activation {self.activation!r}")
        for name in ("num_frequencies", "gaussian_features", "hidden_features", "head_features"):
            if getattr(self, name) < (0 if name == "num_frequencies" else 1):
                raise ValueError(f"ShaderConfig.{name} must be positive, got {getattr(self, name)}")
        if self.hidden_layers < 0 or self.head_layers < 1:
            raise ValueError("ShaderConfig needs hidden_layers >= 0 and head_layers >= 1")


# ----------------------------------------------------------------------------------------------
# Encodings


class PositionalEncoding(nn.Module):
    """``[x, sin(x), cos(x), sin(2x), cos(2x), ..., sin(2^(n-1) x), cos(2^(n-1) x)]``.

    The order and the absence of a pi factor are those of NeRF's embedder as used by NDS
    (``nds/modules/embedder.py``). Input [P, 3] -> output [P, 3 + 6 n].
    """

    def __init__(self, num_frequencies: int, in_features: int = 3) -> None:
        super().__init__()
        self.in_features = in_features
        self.out_features = in_features * (1 + 2 * num_frequencies)
        freqs = 2.0 ** torch.arange(num_frequencies, dtype=torch.float32)
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, x: Tensor) -> Tensor:  # [P, 3] -> [P, 27]
        xf = x[:, None, :] * self.freqs.to(x.dtype)[:, None]  # [P, n, 3]
        # [P, n, 2, 3]: per frequency sin then cos, each a 3-vector, as in NeRF.
        sc = torch.stack([torch.sin(xf), torch.cos(xf)], dim=2)
        return torch.cat([x, sc.reshape(x.shape[0], -1)], dim=-1)


class GaussianFourierFeatures(nn.Module):
    """``[sin(2 pi x B), cos(2 pi x B)]`` with fixed ``B ~ N(0, scale^2)`` of shape [3, m].

    ``B`` is a persistent buffer so that checkpoints reproduce the shader exactly (NDS before
    checkpoint version 2 did not store it). Input [P, 3] -> output [P, 2 m].
    """

    def __init__(self, num_features: int, scale: float, in_features: int = 3) -> None:
        super().__init__()
        self.in_features = in_features
        self.out_features = 2 * num_features
        self.register_buffer("B", torch.randn(in_features, num_features) * scale)

    def forward(self, x: Tensor) -> Tensor:
        # At least float32 even under autocast: 2 pi x B reaches |.| ~ 50, where bfloat16's
        # 8-bit mantissa would leave nothing of the phase.
        dtype = torch.promote_types(x.dtype, torch.float32)
        with torch.autocast(x.device.type, enabled=False):
            proj = (2.0 * math.pi) * (x.to(dtype) @ self.B.to(dtype))
        return torch.cat([torch.sin(proj), torch.cos(proj)], dim=-1)


class Sine(nn.Module):
    """``sin(omega x)``, the SIREN activation."""

    def __init__(self, omega: float) -> None:
        super().__init__()
        self.omega = omega

    def forward(self, x: Tensor) -> Tensor:
        return torch.sin(self.omega * x)

    def extra_repr(self) -> str:
        return f"omega={self.omega}"


# ----------------------------------------------------------------------------------------------
# The shader


def _activation(config: ShaderConfig) -> nn.Module:
    """The hidden activation of ``config``: ReLU or SIREN's sine."""
    return nn.ReLU() if config.activation == "relu" else Sine(config.siren_omega)


def _mlp(dims: list[int], config: ShaderConfig, last_activation: nn.Module | None) -> nn.Sequential:
    """Linear layers ``dims[0] -> dims[1] -> ... -> dims[-1]``; hidden ones activated.

    Initialization as in NDS ``nds/modules/fc.py``: ReLU layers Kaiming-normal (fan_in) with
    zero bias; SIREN layers uniform(-1/n, 1/n) for the first layer of each sub-network and
    uniform(-sqrt(6/n)/w0, sqrt(6/n)/w0) for the others (n = fan_in), default bias.
    """
    layers: list[nn.Module] = []
    n_linear = len(dims) - 1
    for i in range(n_linear):
        lin = nn.Linear(dims[i], dims[i + 1])
        fan_in = dims[i]
        if config.activation == "relu":
            nn.init.kaiming_normal_(lin.weight, a=0.0, nonlinearity="relu", mode="fan_in")
            nn.init.zeros_(lin.bias)
        else:
            bound = 1.0 / fan_in if i == 0 else math.sqrt(6.0 / fan_in) / config.siren_omega
            with torch.no_grad():
                lin.weight.uniform_(-bound, bound)
        layers.append(lin)
        if i < n_linear - 1:
            layers.append(_activation(config))
        elif last_activation is not None:
            layers.append(last_activation)
    return nn.Sequential(*layers)


class NeuralShader(nn.Module):
    """NDS neural shader: ``forward(position, normal, view_dir) -> rgb`` in (0, 1).

    Attributes:
        config: the :class:`ShaderConfig` it was built from (saved in checkpoints).
        encoding: position encoding module, [P, 3] -> [P, encoding.out_features].
        positional: MLP of the encoded position, -> [P, hidden_features] (linear output).
        head: MLP of [h, normal, view_dir] -> [P, 3] sigmoid.
    """

    def __init__(self, config: ShaderConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else ShaderConfig()
        if config.encoding == "positional":
            self.encoding: nn.Module = PositionalEncoding(config.num_frequencies)
            enc_dims = self.encoding.out_features
        elif config.encoding == "gaussian":
            self.encoding = GaussianFourierFeatures(config.gaussian_features, config.gaussian_scale)
            enc_dims = self.encoding.out_features
        else:
            self.encoding = nn.Identity()
            enc_dims = 3
        w = config.hidden_features
        if config.linear_output:
            self.positional = _mlp([enc_dims] + [w] * (config.hidden_layers + 2), config, None)
        else:
            self.positional = _mlp([enc_dims] + [w] * (config.hidden_layers + 1), config, _activation(config))
        hw = config.head_features
        n_light = (3 + 2 * config.light_cosines) if config.light_input else 0
        self.head = _mlp([w + 6 + n_light] + [hw] * config.head_layers + [3], config, nn.Sigmoid())

    def forward(
        self,
        position: Tensor,  # [P, 3] in the normalized cube [-1, 1]^3
        normal: Tensor,  # [P, 3] world axes
        view_dir: Tensor,  # [P, 3] unit, surface -> camera centre
        light_dir: Tensor | None = None,  # [P, 3] unit, surface -> light; needed with light_input
    ) -> Tensor:  # [P, 3] rgb in (0, 1)
        P = position.shape[0]
        assert position.shape == (P, 3), position.shape
        assert normal.shape == (P, 3), normal.shape
        assert view_dir.shape == (P, 3), view_dir.shape
        h = self.positional(self.encoding(position))
        parts = [h, normal.to(h.dtype), view_dir.to(h.dtype)]
        if self.config.light_input:
            if light_dir is None:
                raise ValueError("this shader was trained with the light direction as an input (light_input=True); pass light_dir")
            assert light_dir.shape == (P, 3), light_dir.shape
            parts.append(light_dir.to(h.dtype))
            if self.config.light_cosines:
                parts.append(light_features(normal.detach(), view_dir, light_dir).to(h.dtype))
        return self.head(torch.cat(parts, dim=-1))


def light_features(
    normal: Tensor,  # [P, 3], any length
    view_dir: Tensor,  # [P, 3] unit, surface -> camera
    light_dir: Tensor,  # [P, 3] unit, surface -> light
) -> Tensor:  # [P, 2]: (n.l, r.l)
    """Lambert and Phong cosines: ``n.l`` with the unit normal, and ``r.l`` with ``r`` the view
    direction mirrored about the normal (``r = 2 (n.v) n - v``), in float32 whatever the autocast."""
    with torch.autocast(normal.device.type, enabled=False):
        n = torch.nn.functional.normalize(normal.float(), dim=-1)
        v, l = view_dir.float(), light_dir.float()
        r = 2 * (n * v).sum(-1, keepdim=True) * n - v
        return torch.stack([(n * l).sum(-1), (r * l).sum(-1)], dim=-1)


# ----------------------------------------------------------------------------------------------
# Reduced precision

_BF16_SUPPORT: dict[str, bool] = {}
_BUCKET = 2048  # bf16 point counts are padded to a multiple of this (see ``shade``)
_CHUNK = 16384  # and shaded in chunks of at most this many points
_BF16_WARNED: set[str] = set()


def bf16_supported(device: torch.device | str = "cpu") -> bool:
    """Whether bfloat16 autocast works on ``device`` (cached per device type).

    CUDA: ``torch.cuda.is_bf16_supported()``. CPU: a tiny linear layer is run once under
    ``torch.autocast("cpu", dtype=torch.bfloat16)`` and must produce bfloat16. "Works" is not
    "fast": CPUs without AVX512-BF16 or AMX emulate it, 7-275x slower than float32; whether to
    use it is :func:`studio.precision.resolve_precision`'s decision, not this function's.
    """
    dev = torch.device(device)
    key = dev.type
    if key not in _BF16_SUPPORT:
        ok = False
        try:
            if key == "cuda":
                ok = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
            elif key == "cpu":
                lin = nn.Linear(8, 8)
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                    y = lin(torch.randn(4, 8))
                ok = y.dtype == torch.bfloat16 and bool(torch.isfinite(y).all())
        except Exception:  # an unsupported build raises anything from RuntimeError to AttributeError
            ok = False
        _BF16_SUPPORT[key] = ok
    return _BF16_SUPPORT[key]


def shade(
    shader: NeuralShader,
    position: Tensor,  # [P, 3]
    normal: Tensor,  # [P, 3]
    view_dir: Tensor,  # [P, 3]
    precision: Literal["auto", "bf16", "fp32"] = "fp32",
    *,
    light_dir: Tensor | None = None,  # [P, 3] for shaders with light_input
) -> Tensor:  # [P, 3] float32
    """Run ``shader`` in the requested precision; the result is always float32.

    ``"bf16"`` runs the matrix products under bfloat16 autocast (weights stay float32, Adam
    updates them in float32); the position encoding stays float32. On CPUs with AMX this makes
    forward+backward ~3-5x faster; on CPUs without native bfloat16 it is emulated and several
    times *slower*, which is why callers pass the precision :func:`studio.precision.resolve_precision`
    chose (``"auto"`` asks it here). Where bfloat16 autocast is unsupported it falls back to
    float32 with a warning. Gradients flow to the inputs and the weights either way.
    """
    if precision not in ("auto", "bf16", "fp32"):
        raise ValueError(f"precision must be 'auto', 'bf16' or 'fp32', got {precision!r}")
    device = position.device
    if precision == "auto":
        precision = resolve_precision("auto", device).precision
    if precision == "bf16":
        if bf16_supported(device):
            # oneDNN builds (and caches, ~40 MB each) bf16 kernels per input shape, and every
            # iteration and every novel view brings a new point count: unpadded, the process
            # grew by ~35 MB per iteration (2.3 GB after 60 DTU iterations). So the points go
            # through in chunks of _CHUNK rows, the last one padded up to a multiple of _BUCKET:
            # at most _CHUNK / _BUCKET + 1 = 9 shapes ever, whatever the image size.
            P = position.shape[0]
            if P == 0:
                with torch.autocast(device.type, dtype=torch.bfloat16):
                    return shader(position, normal, view_dir, light_dir).float()
            outs = []
            with torch.autocast(device.type, dtype=torch.bfloat16):
                for s in range(0, P, _CHUNK):
                    x, n, v = position[s : s + _CHUNK], normal[s : s + _CHUNK], view_dir[s : s + _CHUNK]
                    l = None if light_dir is None else light_dir[s : s + _CHUNK]
                    k = x.shape[0]
                    kb = -(-k // _BUCKET) * _BUCKET
                    if kb != k:
                        pad = lambda t: torch.cat([t, t.new_zeros(kb - k, t.shape[1])])  # noqa: E731
                        x, n, v = pad(x), pad(n), pad(v)
                        l = None if l is None else pad(l)
                    outs.append(shader(x, n, v, l)[:k])
            return (outs[0] if len(outs) == 1 else torch.cat(outs)).float()
        if device.type not in _BF16_WARNED:
            _BF16_WARNED.add(device.type)
            warnings.warn(f"bfloat16 autocast unsupported on {device.type}; shading in float32")
    return shader(position, normal, view_dir, light_dir).float()


# ----------------------------------------------------------------------------------------------
# Checkpoints

CHECKPOINT_FORMAT = "studio-shader"
CHECKPOINT_VERSION = 1

def shader_payload(shader: NeuralShader, extra: dict | None = None) -> dict:
    """The self-describing checkpoint of a shader: ``{"format": "studio-shader", "version": 1,
    "config": asdict(config), "state_dict": ..., "extra": extra}`` (tensors on the CPU).
    ``extra`` (e.g. the scene normalization, the iteration) must hold only plain Python values
    and tensors."""
    if extra is not None:
        if not isinstance(extra, dict):
            raise TypeError(f"extra must be a dict or None, got {type(extra).__name__}")
        check_plain(extra)
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": asdict(shader.config),
        "state_dict": {k: v.detach().cpu() for k, v in shader.state_dict().items()},
        "extra": extra,
    }


def save_shader(shader: NeuralShader, path: str | os.PathLike, extra: dict | None = None) -> Path:
    """Write :func:`shader_payload` atomically (a temporary file in the same directory, then
    ``os.replace``: a crash never leaves a half-written checkpoint under ``path``); returns the
    path. Run folders write theirs through ``studio.runfolder.RunFolder``."""
    return atomic_torch_save(shader_payload(shader, extra), Path(path))


def read_shader_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict:
    """Load and validate a checkpoint written by :func:`save_shader`; returns its dict.

    Raises:
        FileNotFoundError: no such file.
        ValueError: (naming the file) it is not a studio shader checkpoint, is truncated or
            corrupt, or comes from a newer version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"shader checkpoint {str(path)!r} does not exist")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise ValueError(
            f"{str(path)!r} is not a readable studio shader checkpoint (truncated, corrupt, or "
            f"another kind of file): {type(e).__name__}: {e}"
        ) from e
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{str(path)!r} is not a studio shader checkpoint (no format={CHECKPOINT_FORMAT!r} "
            "entry); write one with studio.nds.shader.save_shader"
        )
    version = data.get("version")
    if not isinstance(version, int) or version > CHECKPOINT_VERSION:
        raise ValueError(
            f"{str(path)!r} is shader checkpoint version {version!r}; this studio reads versions "
            f"up to {CHECKPOINT_VERSION}"
        )
    if not isinstance(data.get("config"), dict) or not isinstance(data.get("state_dict"), dict):
        raise ValueError(f"{str(path)!r} is a damaged shader checkpoint (config or weights missing)")
    return data


def load_shader(path: str | os.PathLike, map_location: Any = "cpu") -> NeuralShader:
    """Rebuild a :class:`NeuralShader` from a checkpoint; needs no training arguments.

    The returned shader is in eval mode on ``map_location``. Read ``extra`` with
    :func:`read_shader_checkpoint`. Raises ValueError naming the file for anything that is not
    a valid shader checkpoint.
    """
    data = read_shader_checkpoint(path, map_location)
    known = {f.name for f in dataclasses.fields(ShaderConfig)}
    unknown = set(data["config"]) - known
    if unknown:
        raise ValueError(f"{str(path)!r}: unknown shader config fields {sorted(unknown)}")
    try:
        shader = NeuralShader(ShaderConfig(**data["config"]))
        shader.load_state_dict(data["state_dict"], strict=True)
    except (RuntimeError, ValueError, TypeError) as e:
        raise ValueError(f"{str(path)!r}: weights do not match its shader config: {e}") from e
    if isinstance(map_location, (str, torch.device)):
        shader.to(map_location)
    return shader.eval()
