"""Losses (TorchRL ``LossModule``s) and the target-network updater."""
from __future__ import annotations

import torch

from qtopt_torchrl.envs import action_bounds
from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.modules.critic import network_of
from qtopt_torchrl.modules.search import MemorySearch, ProposalSearch, SearchConfig
from qtopt_torchrl.objectives.optim import ClippedAdam
from qtopt_torchrl.objectives.qtopt import PolyakLagUpdate, QTOptLoss
from qtopt_torchrl.objectives.quantile import QuantileQTOptLoss
from qtopt_torchrl.objectives.stabilizers import Stabilizers

__all__ = ["ClippedAdam", "PolyakLagUpdate", "QTOptLoss", "QuantileQTOptLoss", "Stabilizers", "make_loss", "make_optimizer", "make_search", "make_target_updater"]


def make_loss(cfg, critic, action_spec, cem, precision: str, backend=None) -> QTOptLoss:
    """The critic loss for ``cfg.loss`` over ``critic`` (``QuantileQTOptLoss`` for distributional critics); ``backend``:
    what computes its target CEM and critic passes (the run's ``fast.Backend``; ``None``: the reference in
    ``precision``'s dtype)."""
    low, high = action_bounds(action_spec)
    common = dict(
        cem=cem, gamma=cfg.gamma, loss_function=cfg.loss.name, precision=precision, backend=backend,
        kappa=cfg.loss.get("kappa", 1.0), pal_alpha=cfg.loss.get("alpha", 0.4),
        search=make_search(search_config(cfg), low.numel(), critic),
    )
    stabilizers = Stabilizers.of(cfg)
    if getattr(network_of(critic), "distributional", False):
        if stabilizers.in_loss:
            raise ConfigError("stabilizers.target_noise, twin and n_step are for the scalar critic (agent=qtopt): "
                              "set them back to 0, false and 1 with a distributional agent")
        return QuantileQTOptLoss(
            critic, low, high, num_taus=cfg.agent.get("num_taus", 32),
            num_target_taus=cfg.agent.get("num_target_taus", 32), **common,
        )
    return QTOptLoss(
        critic, low, high, target_noise=stabilizers.target_noise, target_noise_clip=stabilizers.target_noise_clip,
        twin=stabilizers.twin, n_step=stabilizers.n_step, **common,
    )


def make_search(config: SearchConfig, action_dim: int, critic) -> MemorySearch | None:
    """The target's maximiser of ``search.kind``: ``None`` (the CEM), ``MemorySearch`` or ``ProposalSearch`` (its
    proposal takes the critic's observations; its initialisation draws from torch's generator)."""
    if config.kind == "memory":
        return MemorySearch(config, action_dim)
    if config.kind == "proposal":
        observation_dim = getattr(network_of(critic), "observation_dim", None)
        if observation_dim is None:
            raise ConfigError(f"search.kind=proposal needs the critic's observation size (an observation_dim "
                              f"attribute, as MLPCritic's): {type(network_of(critic)).__name__} has none")
        return ProposalSearch(config, action_dim, int(observation_dim))
    return None


def search_config(cfg) -> SearchConfig:
    """The target's maximiser of ``cfg`` (``search``; the CEM in configs that predate it)."""
    return SearchConfig.of(cfg)


def make_target_updater(cfg, loss: QTOptLoss) -> PolyakLagUpdate:
    """Polyak-averaged theta1 plus its lagged copy theta2, stepped once per gradient step."""
    return PolyakLagUpdate(loss, tau=cfg.target.tau, lag=cfg.target.lag)


def make_optimizer(params, lr: float, device: torch.device, max_grad_norm: float | None = None) -> ClippedAdam:
    """The critic's Adam, its step clipping the gradient norm to ``max_grad_norm`` (``optim.max_grad_norm``).
    Fused (one kernel for all parameters) on CPU and CUDA: at QT-Opt's sizes the default multi-tensor Adam
    spends its 0.7 ms a step in per-op overhead, the fused one 0.3 ms, and ``ClippedAdam``'s direct call of
    it, the clip included, 0.12 ms."""
    return ClippedAdam(params, lr=lr, max_grad_norm=max_grad_norm, fused=device.type in ("cpu", "cuda"))
