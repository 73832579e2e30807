"""The radiance field: a hash-grid encoding, a density MLP and a colour MLP (Instant-NGP's
network, Mueller et al. 2022, Sec. 5.4), and its self-describing checkpoint ``field.pt``.

``density(x)``: hash encoding of the normalized position -> 1 hidden layer -> raw density and
``geo_features`` features; ``sigma = exp(raw + density_bias)`` with the exponential's
gradient clamped (nerfacc's ``trunc_exp``). ``color(geo, view_dir, light_dir, normal)``: the
features with the spherical-harmonics encoding of the direction of travel (degree 4: 16
values), and where the field was trained with them, the SH encoding of the sun direction and
the density-gradient normal with its cosine to the sun -> 2 hidden layers -> sigmoid RGB.
Directions are in world (= normalized) axes, so that the same checkpoint renders any camera.

This module needs only torch and :mod:`studio.nerf.hashgrid` / :mod:`studio.nerf.config`:
``load_field(path)`` works in a process that never imports the training loop.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from studio.checkpoint import atomic_torch_save, check_plain
from studio.nerf.config import FieldConfig, HashGridConfig
from studio.nerf.hashgrid import HashGrid, grid_layout, hash_encode_head_gradient

__all__ = ["FIELD_FORMAT", "RadianceField", "load_field", "read_field_checkpoint", "save_field", "sh_encode"]

FIELD_FORMAT = "studio-nerf-field"
FIELD_VERSION = 1


class _TruncExp(torch.autograd.Function):
    """``exp`` whose backward clamps its argument at 15 (nerfacc / torch-ngp): a large raw density
    early in training must not produce an overflowing gradient."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, g: Tensor) -> Tensor:
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(max=15))


def trunc_exp(x: Tensor) -> Tensor:
    return _TruncExp.apply(x)


def sh_encode(d: Tensor, degree: int) -> Tensor:
    """Real spherical harmonics of unit directions ``d`` [P, 3] up to ``degree`` - 1 (1 to 4):
    [P, degree^2], in the order and normalization of tiny-cuda-nn's SphericalHarmonics."""
    assert d.dim() == 2 and d.shape[1] == 3, d.shape
    if not 1 <= degree <= 4:
        raise ValueError(f"SH degree must be 1..4, got {degree}")
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree > 1:
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree > 2:
        x2, y2, z2 = x * x, y * y, z * z
        out += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z, 0.94617469575755997 * z2 - 0.31539156525251999,
                -1.0925484305920792 * x * z, 0.54627421529603959 * (x2 - y2)]
    if degree > 3:
        out += [0.59004358992664352 * y * (-3 * x2 + y2), 2.8906114426405538 * x * y * z,
                0.45704579946446572 * y * (1 - 5 * z2), 0.3731763325901154 * z * (5 * z2 - 3),
                0.45704579946446572 * x * (1 - 5 * z2), 1.4453057213202769 * z * (x2 - y2),
                0.59004358992664352 * x * (-x2 + 3 * y2)]
    return torch.stack(out, -1)


def _mlp(d_in: int, hidden: int, layers: int, d_out: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = d_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, d_out))
    return nn.Sequential(*mods)


class RadianceField(nn.Module):
    """Density and colour at normalized positions (the bounding box inside [-1, 1]^3).

    Args:
        grid: the hash encoding's settings.
        config: the MLPs and their inputs.
        generator: random source of the hash table's initialization.
    """

    def __init__(self, grid: HashGridConfig | None = None, config: FieldConfig | None = None,
                 generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.grid_config = grid if grid is not None else HashGridConfig()
        self.config = config if config is not None else FieldConfig()
        g, c = self.grid_config, self.config
        self.encoding = HashGrid(grid_layout(g.levels, g.features, g.log2_table_size, g.base_resolution, g.finest_resolution),
                                 generator)
        self.density_net = _mlp(self.encoding.out_features, c.density_hidden, c.density_layers, 1 + c.geo_features)
        n_in = c.geo_features + c.view_sh_degree**2
        if c.light_input:
            n_in += c.view_sh_degree**2
        if c.normal_input:
            n_in += 3 + (1 if c.light_input else 0)
        self.color_net = _mlp(n_in, c.color_hidden, c.color_layers, 3)

    # ------------------------------------------------------------------ density
    @property
    def _bias(self) -> float:
        b = self.config.density_bias
        return -1.0 if b is None else float(b)

    def _unit(self, x: Tensor) -> Tensor:
        return (x + 1) * 0.5  # [-1, 1]^3 -> the encoding's unit cube

    def density(self, x: Tensor, enc: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """x [P, 3] normalized -> (sigma [P] >= 0 per normalized length, geo [P, geo_features]).
        ``enc``: :meth:`encode` of ``x`` from before (not recomputed; the table's gradient still flows)."""
        h = self.density_net(self.encoding(self._unit(x), enc))
        return trunc_exp(h[:, 0] + self._bias), h[:, 1:]

    @torch.no_grad()
    def encode(self, x: Tensor) -> Tensor:
        """[P, 3] normalized -> [P, L * F] the hash encoding, without autograd."""
        return self.encoding(self._unit(x))

    @torch.no_grad()
    def density_and_normal(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(sigma [P], geo [P, G], normal [P, 3]) without autograd: the outward unit normal
        ``-grad sigma / |grad sigma|``, the density MLP differentiated in reverse mode block by
        block and the encoding by its analytic Jacobian
        (:func:`studio.nerf.hashgrid.hash_encode_head_gradient`)."""
        layers = list(self.density_net)

        def head(enc: Tensor) -> tuple[Tensor, Tensor]:
            h, masks = enc, []
            for m in layers:
                if isinstance(m, nn.Linear):
                    h = m(h)
                else:  # ReLU
                    masks.append(h > 0)
                    h = h.clamp_min(0)
            v = None  # d raw / d (the input of each layer, from the last back), raw = h[:, 0]
            for m in reversed(layers):
                if isinstance(m, nn.Linear):
                    v = m.weight[:1].expand(len(h), -1) if v is None else v @ m.weight
                else:
                    v = v * masks.pop()
            return h, v

        h, grad = hash_encode_head_gradient(self._unit(x), self.encoding.table, self.encoding.layout, head)
        # grad: d raw / d unit; d unit / d x = 1/2 and sigma = exp(raw + bias) keep its direction
        normal = -torch.nn.functional.normalize(grad, dim=-1)
        return trunc_exp(h[:, 0] + self._bias), h[:, 1:], normal

    # ------------------------------------------------------------------ colour
    def color(self, geo: Tensor, view_dir: Tensor, light_dir: Tensor | None = None, normal: Tensor | None = None) -> Tensor:
        """RGB [P, 3] in (0, 1).

        Args:
            geo: [P, G] features from :meth:`density`.
            view_dir: [P, 3] unit direction of travel of the ray (camera -> point), world axes.
            light_dir: [P, 3] unit direction towards the sun; needed with ``light_input``.
            normal: [P, 3] unit outward normal; needed with ``normal_input``.
        """
        c = self.config
        parts = [geo, sh_encode(view_dir, c.view_sh_degree)]
        if c.light_input:
            if light_dir is None:
                raise ValueError("this field was trained with the sun direction as an input (light_input); pass light_dir")
            parts.append(sh_encode(light_dir, c.view_sh_degree))
        if c.normal_input:
            if normal is None:
                raise ValueError("this field takes the density normal as an input (normal_input); pass normal")
            parts.append(normal)
            if c.light_input:
                parts.append((normal * light_dir).sum(-1, keepdim=True))
        return torch.sigmoid(self.color_net(torch.cat(parts, -1)))

    def forward(self, x: Tensor, view_dir: Tensor, light_dir: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(sigma [P], rgb [P, 3]) at normalized points x [P, 3]."""
        if self.config.normal_input:
            _, _, normal = self.density_and_normal(x)
        else:
            normal = None
        sigma, geo = self.density(x)
        return sigma, self.color(geo, view_dir, light_dir, normal)

    def mlp_parameters(self) -> list[nn.Parameter]:
        return [*self.density_net.parameters(), *self.color_net.parameters()]


# ---------------------------------------------------------------------------------- checkpoints
def field_payload(field: RadianceField, normalization: dict | None = None, extra: dict | None = None) -> dict:
    """``{"format": "studio-nerf-field", "version", "config": {"grid", "field"}, "state_dict",
    "normalization": {"center", "scale"}, "extra"}``; ``extra`` (the occupancy grid, the box, the
    step, the default light...) must hold only plain values and tensors."""
    payload = {
        "format": FIELD_FORMAT,
        "version": FIELD_VERSION,
        "config": {"grid": dataclasses.asdict(field.grid_config), "field": dataclasses.asdict(field.config)},
        "state_dict": {k: v.detach().cpu() for k, v in field.state_dict().items()},
        "normalization": normalization,
        "extra": extra,
    }
    check_plain(payload["normalization"], "normalization")
    check_plain(payload["extra"], "extra")
    return payload


def save_field(field: RadianceField, path: str | os.PathLike, normalization: dict | None = None,
               extra: dict | None = None) -> Path:
    """Write :func:`field_payload` atomically (temporary file, then rename); returns the path.
    Run folders write theirs through ``studio.runfolder.RunFolder``."""
    return atomic_torch_save(field_payload(field, normalization, extra), Path(path))


def read_field_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict:
    """Load and validate a ``field.pt``; returns its dict. Raises FileNotFoundError, or ValueError
    naming the file when it is not a readable field checkpoint of a known version."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such field checkpoint")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many kinds on a corrupt file
        raise ValueError(f"{path}: not a readable field checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict) or data.get("format") != FIELD_FORMAT:
        raise ValueError(f"{path}: not a studio NeRF field checkpoint (no format={FIELD_FORMAT!r})")
    if not isinstance(data.get("version"), int) or data["version"] > FIELD_VERSION:
        raise ValueError(f"{path}: field checkpoint version {data.get('version')!r}; this studio reads up to {FIELD_VERSION}")
    if not isinstance(data.get("config"), dict) or not isinstance(data.get("state_dict"), dict):
        raise ValueError(f"{path}: damaged field checkpoint (config or weights missing)")
    return data


def field_from_checkpoint(data: dict, where: str = "field.pt") -> RadianceField:
    """Rebuild the field from a dict of :func:`read_field_checkpoint` (eval mode)."""
    def build(cls, d):
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d or {}) - known
        if unknown:
            raise ValueError(f"{where}: unknown {cls.__name__} fields {sorted(unknown)}")
        return cls(**(d or {}))

    try:
        field = RadianceField(build(HashGridConfig, data["config"].get("grid")), build(FieldConfig, data["config"].get("field")))
        state = dict(data["state_dict"])
        table = state.get("encoding.table")
        if table is not None and tuple(table.shape[::-1]) == tuple(field.encoding.table.shape) and table.shape[0] < table.shape[1]:
            state["encoding.table"] = table.t().contiguous()  # the first files stored it feature-major, [F, L*T]
        field.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError, KeyError) as e:
        raise ValueError(f"{where}: weights do not match the field's config ({type(e).__name__}: {e})") from None
    return field.eval()


def load_field(path: str | os.PathLike, map_location: Any = "cpu") -> RadianceField:
    """The :class:`RadianceField` of a ``field.pt`` (eval mode); its normalization and extras are
    in :func:`read_field_checkpoint`. Needs no training code."""
    return field_from_checkpoint(read_field_checkpoint(path, map_location), str(path))
