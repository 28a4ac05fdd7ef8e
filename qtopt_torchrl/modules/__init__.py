"""Critics, the CEM actor and exploration: the *DNN model* and *CEM* blocks of the paper's Fig. 1."""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import AdditiveGaussianModule, EGreedyModule

from qtopt_torchrl.envs import action_bounds
from qtopt_torchrl.fast import Backend
from qtopt_torchrl.modules.cem import CEMActor, CEMConfig, cem_maximize, critic_scorer
from qtopt_torchrl.modules.critic import IQNCritic, LateActionCritic, MLPCritic, QRCritic, critic_module, network_of
from qtopt_torchrl.modules.registry import CRITICS, build_critic, critic_class, register_critic

__all__ = [
    "CRITICS",
    "CEMActor",
    "CEMConfig",
    "IQNCritic",
    "LateActionCritic",
    "MLPCritic",
    "QRCritic",
    "cem_maximize",
    "critic_scorer",
    "critic_module",
    "make_critic",
    "network_of",
    "make_actor",
    "make_exploration_policy",
    "register_critic",
]


def make_critic(agent_cfg, observation_dim: int, action_dim: int, exploration_cfg=None,
                layer_norm: bool = False) -> TensorDictModule:
    """The critic named by ``agent.critic`` (``modules.registry``), as ``(observation, action) -> state_action_value``.

    With ``exploration.name=noisy`` its last layer is a ``NoisyLinear`` of ``exploration.sigma_init``; with
    ``layer_norm`` (``stabilizers.layer_norm``, scalar critics only) it is a ``LayerNormCritic``.
    """
    noisy = exploration_cfg is not None and exploration_cfg.name == "noisy"
    sigma = float(exploration_cfg.sigma_init) if noisy else None
    cls = critic_class(agent_cfg.critic)
    if layer_norm:
        if cls is not MLPCritic:
            raise ValueError(f"stabilizers.layer_norm is for agent.critic=mlp, not {agent_cfg.critic!r}")
        from qtopt_torchrl.modules.layernorm import LayerNormCritic

        cls = LayerNormCritic
    return critic_module(build_critic(agent_cfg, observation_dim, action_dim, sigma, cls))


def make_actor(critic: nn.Module, action_spec, cem: CEMConfig, precision: str,
               proposal: nn.Module | None = None, backend: Backend | None = None) -> CEMActor:
    """The greedy CEM actor over ``critic`` for an env's (bounded) ``action_spec``; ``proposal``: where
    ``cem.start=proposal`` starts each state's CEM (the loss's ``proposal``; settable later as ``actor.proposal``);
    ``backend``: what scores its candidates (the run's, ``fast.Backend.from_config``; ``None``: the reference in
    ``precision``'s dtype)."""
    low, high = action_bounds(action_spec)
    return CEMActor(critic, low, high, cem, precision, proposal=proposal, backend=backend)


def make_exploration_policy(actor: CEMActor, action_spec, exploration_cfg) -> nn.Module:
    """The acting policy: CEM, then epsilon-greedy (TorchRL's ``EGreedyModule``, uniform over the box) or
    Gaussian noise (``exploration=gaussian``: TorchRL's ``AdditiveGaussianModule``, std ``sigma`` half-widths of
    the box per dimension, the sum projected back into the box).

    Both modules (like a noisy critic's noise) only act under ``ExplorationType.RANDOM`` (the collector's
    default), so the same policy is greedy under ``DETERMINISTIC`` at evaluation. With noisy nets the
    exploration is the critic's noise and epsilon is 0 (the paper): the CEM alone.
    """
    if exploration_cfg.name == "noisy":
        return actor
    if exploration_cfg.name == "gaussian":
        sigma = float(exploration_cfg.sigma)
        if not sigma > 0:
            raise ValueError(f"exploration.sigma must be > 0, got {sigma}")
        low, high = action_bounds(action_spec)
        # (its std argument scales the unit normal per dimension; sigma_end = sigma_init: a constant std)
        noise = AdditiveGaussianModule(action_spec, sigma_init=sigma, sigma_end=sigma, annealing_num_steps=1,
                                       std=((high - low) / 2).tolist())
        return TensorDictSequential(actor, noise)
    if exploration_cfg.name != "epsilon":
        raise ValueError(f"exploration.name must be epsilon, noisy or gaussian, got {exploration_cfg.name!r}")
    eps = float(exploration_cfg.epsilon)
    if not 0.0 <= eps <= 1.0:
        raise ValueError(f"exploration.epsilon must be in [0, 1], got {eps}")
    greedy = EGreedyModule(action_spec, eps_init=eps, eps_end=eps, annealing_num_steps=1)
    return TensorDictSequential(actor, greedy)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; anything else is passed to ``torch.device``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
