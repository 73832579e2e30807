"""What changes while a NeRF run goes, kept apart from its frozen recipe (the
:class:`~studio.nerf.config.NerfConfig`): the studio's controls of the training's length, the
learning-rate schedule's ends and the loss weights. Saved in ``session.pt``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from studio.nerf.config import NerfConfig, NerfLossConfig


@dataclass
class NerfRunState:
    """The running values of a NeRF session."""

    iterations: int
    """Total iterations (the end of the learning-rate decay)."""
    lr: float
    """Peak learning rate after the warm-up."""
    lr_final: float
    """Learning rate at the last iteration."""
    loss: NerfLossConfig
    """The objective's weights (frozen: a change replaces it)."""

    @classmethod
    def from_config(cls, cfg: NerfConfig) -> "NerfRunState":
        return cls(int(cfg.optim.iterations), float(cfg.optim.lr), float(cfg.optim.lr_final), cfg.loss)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def restore(cls, saved: dict, saved_config: NerfConfig, config: NerfConfig) -> "NerfRunState":
        """The state to continue with from a ``session.pt`` dict: a value changed live before the
        save (it differs from ``saved_config``'s) is kept, the others follow ``config`` (the one
        the session continues with, e.g. after ``--resume --iterations N``)."""
        d = saved.get("state")
        now = cls.from_config(config)
        if not isinstance(d, dict):  # saved before the state was recorded
            return now
        then = cls.from_config(saved_config)
        vals = {}
        for f in dataclasses.fields(cls):
            if f.name == "loss":
                loss = NerfLossConfig(**{k: v for k, v in d.get("loss", {}).items() if k in {g.name for g in dataclasses.fields(NerfLossConfig)}})
                vals["loss"] = dataclasses.replace(now.loss, **{g.name: getattr(loss, g.name) for g in dataclasses.fields(loss)
                                                                 if getattr(loss, g.name) != getattr(then.loss, g.name)})
            else:
                live = d.get(f.name, getattr(then, f.name))
                vals[f.name] = live if live != getattr(then, f.name) else getattr(now, f.name)
        return cls(**vals)
