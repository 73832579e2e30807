"""Settings of any method's dataclass config: ``--set section.field=value`` overrides and the
plain-dict form that ``config.json`` holds."""

from __future__ import annotations

import ast
import dataclasses
import typing
from pathlib import Path


def replace_path(cfg, key: str, value):
    """A copy of the frozen dataclass ``cfg`` with the field at the dotted ``key`` set to
    ``value`` (``"optim.iterations"``); the sections on the path are copied, the rest shared."""
    head, _, rest = key.partition(".")
    if not dataclasses.is_dataclass(cfg) or head not in {f.name for f in dataclasses.fields(cfg)}:
        raise ValueError(f"{key!r}: no such setting in {type(cfg).__name__}")
    return dataclasses.replace(cfg, **{head: replace_path(getattr(cfg, head), rest, value) if rest else value})


def with_settings(cfg, settings: dict[str, object] | None = None, **top: object):
    """A copy of ``cfg`` with each dotted key of ``settings`` (``{"optim.iterations": 60}``) and each
    top-level keyword (``seed=1``) replaced: configs are frozen, so this is how one changes."""
    for key, value in {**(settings or {}), **top}.items():
        cfg = replace_path(cfg, key, value)
    return cfg


def apply_overrides(cfg, assignments: list[str]):
    """``cfg`` with fields set from ``section.field=value`` strings (``shader.encoding=gaussian``,
    ``seed=1``): a new config (configs are frozen); ``cfg`` is not changed.

    Values are Python literals (``True``, ``2e-3``, ``(500, 1000)``); anything else is taken as a
    string. An unknown name is a ``ValueError`` that names it, and so is a value the section's
    own checks refuse (``ShaderConfig.__post_init__``).
    """
    for a in assignments:
        key, sep, value = a.partition("=")
        key = key.strip()
        *path, name = key.split(".")
        obj = cfg
        for p in path:
            obj = getattr(obj, p, None)
            if not dataclasses.is_dataclass(obj):
                break
        is_field = dataclasses.is_dataclass(obj) and name in {f.name for f in dataclasses.fields(obj)}
        if not (sep and value and is_field) or dataclasses.is_dataclass(getattr(obj, name)):
            raise ValueError(f"{a!r}: no such setting (use section.field=value, e.g. shader.encoding=gaussian or seed=1)")
        try:
            v = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            v = value
        old = getattr(obj, name)
        if isinstance(old, tuple) and isinstance(v, (int, float)):
            v = (v,)
        elif isinstance(old, tuple) and isinstance(v, list):
            v = tuple(v)
        elif isinstance(old, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        elif old is not None and not isinstance(v, type(old)) and not (isinstance(old, Path) and isinstance(v, str)):
            raise ValueError(f"{a!r}: {key} takes a {type(old).__name__}, got {v!r}")
        hint = typing.get_type_hints(type(obj)).get(name)
        choices = typing.get_args(hint) if typing.get_origin(hint) is typing.Literal else ()
        if choices and v not in choices:
            raise ValueError(f"{a!r}: {key} is one of {', '.join(map(str, choices))}")
        try:  # dataclasses.replace runs the section's own checks (__post_init__)
            cfg = replace_path(cfg, key, Path(v) if isinstance(old, Path) else v)
        except ValueError as e:
            raise ValueError(f"{a!r}: {e}") from e
    return cfg


def config_to_dict(cfg) -> dict:
    def conv(x):
        if isinstance(x, Path):
            return str(x)
        if isinstance(x, tuple):
            return list(x)
        if isinstance(x, dict):
            return {k: conv(v) for k, v in x.items()}
        return x

    return conv(dataclasses.asdict(cfg))
