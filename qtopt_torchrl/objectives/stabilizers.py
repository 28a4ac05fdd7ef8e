"""``stabilizers`` in the config: the stabilisers TD3 put on actor-critic methods, as options of ``QTOptLoss``.

The diagnosis of docs/learning.md: the critic cannot rank actions while the max in its target chases its own
errors. Target smoothing, an independent twin critic and n-step returns attack that loop; ``QTOptLoss`` runs
each (its module docstring says where in the target), and all are off in vanilla QT-Opt. ``Stabilizers`` reads
and checks the block; ``DISCOUNT_KEY`` is where an n-step transition keeps its own discount ``gamma^m``.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, fields

from torch import nn

DISCOUNT_KEY = "discount"


def independent_copy(critic: nn.Module) -> nn.Module:
    """A copy of ``critic`` with freshly initialised weights (each layer's own ``reset_parameters``)."""
    twin = copy.deepcopy(critic)
    for module in twin.modules():
        if module is not twin and hasattr(module, "reset_parameters"):
            module.reset_parameters()
    return twin


@dataclass(frozen=True)
class Stabilizers:
    """``cfg.stabilizers`` with its defaults (vanilla QT-Opt) for configs that predate it."""

    target_noise: float = 0.0
    target_noise_clip: float = 0.5
    twin: bool = False
    n_step: int = 1
    layer_norm: bool = False

    @classmethod
    def of(cls, cfg) -> "Stabilizers":
        """The settings of ``cfg`` (a composed config), one-line ``ConfigError`` for a bad value."""
        from omegaconf import OmegaConf

        from qtopt_torchrl.errors import ConfigError

        given = OmegaConf.select(cfg, "stabilizers", default=None) or {}
        unknown = set(given) - {f.name for f in fields(cls)}
        if unknown:
            raise ConfigError(f"stabilizers.{sorted(unknown)[0]} is not a setting; known: "
                              f"{', '.join(f.name for f in fields(cls))}")
        settings = cls(**given)
        for name in ("twin", "layer_norm"):
            if not isinstance(getattr(settings, name), bool):
                raise ConfigError(f"stabilizers.{name}={getattr(settings, name)!r} must be true or false")
        if not (isinstance(settings.n_step, int) and not isinstance(settings.n_step, bool) and settings.n_step >= 1):
            raise ConfigError(f"stabilizers.n_step={settings.n_step!r} must be an integer >= 1 (1: one-step targets)")
        for name in ("target_noise", "target_noise_clip"):
            if not float(getattr(settings, name)) >= 0:
                raise ConfigError(f"stabilizers.{name}={getattr(settings, name)} must be >= 0")
        if settings.n_step > 1 and OmegaConf.select(cfg, "distributed.name", default="none") != "none":
            raise ConfigError("stabilizers.n_step > 1 needs the single-process loop (distributed=none): Ray's "
                              "collectors write one-step transitions into the data buffer themselves")
        return settings

    @property
    def in_loss(self) -> bool:
        """Whether any of them is on in the loss (anything but the critic's normalisation)."""
        return self.target_noise > 0 or self.twin or self.n_step > 1
