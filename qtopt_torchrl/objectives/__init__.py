"""Losses (TorchRL ``LossModule``s) and the target-network updater."""
from __future__ import annotations

import torch

from qtopt_torchrl.envs import action_bounds
from qtopt_torchrl.modules.critic import network_of
from qtopt_torchrl.objectives.qtopt import PolyakLagUpdate, QTOptLoss
from qtopt_torchrl.objectives.quantile import QuantileQTOptLoss

__all__ = ["PolyakLagUpdate", "QTOptLoss", "QuantileQTOptLoss", "make_loss", "make_optimizer", "make_target_updater"]


def make_loss(cfg, critic, action_spec, cem, precision: str) -> QTOptLoss:
    """The critic loss for ``cfg.loss`` over ``critic`` (``QuantileQTOptLoss`` for distributional critics)."""
    low, high = action_bounds(action_spec)
    common = dict(
        cem=cem, gamma=cfg.gamma, loss_function=cfg.loss.name, precision=precision,
        kappa=cfg.loss.get("kappa", 1.0), pal_alpha=cfg.loss.get("alpha", 0.4),
    )
    if getattr(network_of(critic), "distributional", False):
        return QuantileQTOptLoss(
            critic, low, high, num_taus=cfg.agent.get("num_taus", 32),
            num_target_taus=cfg.agent.get("num_target_taus", 32), **common,
        )
    return QTOptLoss(critic, low, high, **common)


def make_target_updater(cfg, loss: QTOptLoss) -> PolyakLagUpdate:
    """Polyak-averaged theta1 plus its lagged copy theta2, stepped once per gradient step."""
    return PolyakLagUpdate(loss, tau=cfg.target.tau, lag=cfg.target.lag)


def make_optimizer(params, lr: float, device: torch.device) -> torch.optim.Adam:
    """The critic's Adam. Fused (one kernel for all parameters) on CPU and CUDA: at QT-Opt's sizes the
    default multi-tensor Adam spends its 0.7 ms a step in per-op overhead, the fused one 0.3 ms."""
    return torch.optim.Adam(params, lr=lr, fused=device.type in ("cpu", "cuda"))
