"""``StabilizedQTOptLoss``: QT-Opt's loss with the stabilisers TD3 put on actor-critic methods, each optional.

Issue 20's diagnosis: the critic cannot rank actions while the max in its target chases its own errors. The
options below attack that loop; all are off in vanilla QT-Opt (``stabilizers`` in ``conf/config.yaml``):

- target smoothing (``target_noise``, ``target_noise_clip``; Fujimoto et al. 2018, section 5.3): the target
  scores ``a* + clip(N(0, sigma), -c, c)`` (box units, then clipped to the box), so a narrow spike of the
  critic's error at the CEM's argmax does not pass into the target;
- an independent twin critic (``twin``): a second critic with its own initialisation and its own Polyak
  target, trained on the same targets; the target's clipped minimum is ``min(Q_theta1, Q'_theta1')`` at
  the CEM's ``a*`` (of ``Q_theta1``), in place of QT-Opt's lagged copy theta2, whose errors are those of
  theta1 a few hundred steps earlier;
- n-step returns (``data.nstep``): a transition may carry its own ``discount`` (``gamma^m`` for an
  ``m``-step return), used in place of ``gamma``.

``fast.update.PlainUpdate`` runs target smoothing and the twin on plain tensors too (the same draws and
arithmetic as ``compute_target`` / ``forward`` here, ``tests/test_plain_update.py``); n-step returns take the
general path.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, fields

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from qtopt_torchrl.modules.critic import network_of
from qtopt_torchrl.objectives.functional import clipped_double_q_target
from qtopt_torchrl.objectives.qtopt import QTOptLoss

DISCOUNT_KEY = "discount"


def independent_copy(critic: nn.Module) -> nn.Module:
    """A copy of ``critic`` with freshly initialised weights (each layer's own ``reset_parameters``)."""
    twin = copy.deepcopy(critic)
    for module in twin.modules():
        if module is not twin and hasattr(module, "reset_parameters"):
            module.reset_parameters()
    return twin


class StabilizedQTOptLoss(QTOptLoss):
    """``QTOptLoss`` with target smoothing, an independent twin critic and per-transition discounts.

    Args:
        critic, action_low, action_high, cem, gamma, loss_function, precision, kappa, pal_alpha: as ``QTOptLoss``.
        target_noise: std of the Gaussian added to the target's ``a*``, in half-widths of the box (0: none).
        target_noise_clip: the noise is clipped to +-this many half-widths before the action is clipped to the box.
        twin: train an independent second critic; the target's minimum is over both critics' Polyak targets.
        n_step: the data's n-step horizon (``stabilizers.n_step``): above 1 the transitions carry their own
            ``discount``, which ``discount`` reads (the plain update does not: it leaves those to this path).
    """

    twin_value_network: nn.Module
    twin_value_network_params: TensorDictParams
    target_twin_value_network_params: TensorDictParams

    def __init__(self, critic: nn.Module, action_low, action_high, *, target_noise: float = 0.0,
                 target_noise_clip: float = 0.5, twin: bool = False, n_step: int = 1, **kwargs):
        super().__init__(critic, action_low, action_high, **kwargs)
        if target_noise < 0 or target_noise_clip < 0:
            raise ValueError(
                f"stabilizers.target_noise={target_noise} and target_noise_clip={target_noise_clip} must be >= 0"
            )
        self.target_noise, self.target_noise_clip, self.twin = float(target_noise), float(target_noise_clip), twin
        self.n_step = int(n_step)
        if twin:  # its own parameters (trained) and a Polyak target (stepped by the same target updater)
            self.convert_to_functional(independent_copy(critic), "twin_value_network", create_target_params=True)

    # ----------------------------------------------------------------------------- targets
    def smooth(self, action: torch.Tensor) -> torch.Tensor:
        """``action`` plus clipped Gaussian noise (half-widths of the box), clipped to the box."""
        if self.target_noise == 0.0:
            return action
        half = (self.action_high - self.action_low) / 2
        noise = (torch.randn_like(action) * self.target_noise).clamp_(-self.target_noise_clip, self.target_noise_clip)
        return torch.maximum(torch.minimum(action + noise * half, self.action_high), self.action_low)

    def twin_q(self, observation: torch.Tensor, action: torch.Tensor, params) -> torch.Tensor:
        """The twin critic's ``Q [B]`` under ``params`` (its theta or its Polyak target)."""
        with set_exploration_type(ExplorationType.RANDOM), params.to_module(self.twin_value_network):
            return self.q(network_of(self.twin_value_network), observation, action)

    def discount(self, tensordict: TensorDictBase) -> torch.Tensor | float:
        """``gamma``, or each transition's own ``discount`` (``gamma^m`` of an m-step return) where stored."""
        discount = tensordict.get(DISCOUNT_KEY, None)
        return self.gamma if discount is None else discount.reshape(-1).to(torch.float32)

    @torch.no_grad()
    def compute_target(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Clipped double-Q target ``y [B]`` with the configured stabilisers (no gradient)."""
        next_obs, reward, terminated = self.target_inputs(tensordict)
        network = network_of(self.value_network)
        with set_exploration_type(ExplorationType.RANDOM), self.params_in(self.target_value_network_params):
            action = self.smooth(self.target_action(next_obs, tensordict)[0])  # (theta1's Q at a* would be of the unsmoothed a*)
            q1 = self.q(network, next_obs, action)
        if self.twin:
            q2 = self.twin_q(next_obs, action, self.target_twin_value_network_params)
        else:
            with set_exploration_type(ExplorationType.RANDOM), self.params_in(self.lagged_value_network_params):
                q2 = self.q(network, next_obs, action)
        return clipped_double_q_target(reward, terminated, self.discount(tensordict), q1, q2)

    # ----------------------------------------------------------------------------- loss
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        if self.twin and tensordict.get(k.target_value, None) is None:  # (one target for both critics)
            tensordict.set(k.target_value, self.compute_target(tensordict))
        out = super().forward(tensordict)
        if not self.twin:
            return out
        target = tensordict.get(k.target_value).reshape(-1)
        q = self.twin_q(tensordict.get(k.observation), tensordict.get(k.action), self.twin_value_network_params)
        delta = q - target
        twin_loss = self.reduce(self.element_loss(delta), delta, tensordict.get(k.priority_weight, None))
        out.set("loss_value", out["loss_value"] + twin_loss)
        return out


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
        """Whether the loss needs ``StabilizedQTOptLoss`` (anything but the critic's normalisation)."""
        return self.target_noise > 0 or self.twin or self.n_step > 1
