"""The distributional critics' fast paths, on the fused kernels (``fast.kernel``): IQN's last-layer head and the
quantile Huber loss. ``QuantileQTOptLoss`` reaches these through its backend (``fast.backend.Backend``: its
``quantiles``, ``lagged_quantiles`` and ``quantile_huber``), which passes ``fused`` (``Backend.fused``: the kernels are
on and run here); each falls back to the reference where its kernel does not run (``IQNCritic.quantiles_at``;
``fused_quantile_huber_loss`` returns ``None``, and the backend takes ``objectives.functional.quantile_huber_loss``).

- ``quantiles_at``: with the embedding at the last layer, ``Z = (w * h) . relu(W cos + b) + b_head`` with the cosines
  and the ``[*B, T, H]`` embedding made in the kernel, a block of rows at a time (torch's version writes and
  re-reads the cosines and four ``[256, 32, 256]`` tensors, 8 MB each, forward and backward). The same quantity
  and gradients, within about 3e-5 of the fp32 formula's scale (two-part bf16 splits, ``tests/test_fused_kernel.py``).
- ``lagged_quantiles``: the target's theta1 and theta2 heads in one kernel pass, their fractions' cosines once.
- ``fused_quantile_huber_loss``: one pass over the pairs that also computes the gradient (Q2R-Opt's 256 x 100 x 100
  pairs: 0.3 ms against 11.6 for the formula, ``benchmarks/bench_cem.py``).

(This module imports nothing of the package outside ``fast``: the losses that call it sit above it.)
"""
from __future__ import annotations

import torch

from qtopt_torchrl.fast.kernel import (
    fused_iqn_applies, fused_iqn_head, fused_iqn_heads, fused_quantile_applies, fused_quantile_huber,
)
from qtopt_torchrl.fast.plain import plain_features, plain_layers, relu_mlp


def _last_layer_iqn(critic) -> bool:
    return getattr(critic, "embedding_layer", None) == "last"


def _hidden(critic, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``critic.hidden(observation, action)`` of an IQN critic with the embedding at the last layer, on
    ``plain_features`` (an addmm a layer, the ReLUs in place) for a flat batch and a ReLU torso: the module chain's
    calls cost a fifth of its matmuls at the 256 states of a batch (0.5 against 0.4 ms a pass here)."""
    if observation.dim() == 2 and action.dim() == 2 and relu_mlp(critic):
        return plain_features(plain_layers(critic, head=False), observation, action)[-1]
    return critic.hidden(observation, action)


def quantiles_at(critic, hidden: torch.Tensor, taus: torch.Tensor, fused: bool) -> torch.Tensor:
    """``critic.quantiles_at(hidden, taus)`` ``[*B, T]``, on the kernel for an IQN critic with the embedding at the
    last layer, fp32 CPU tensors and ``fused`` (the backend's kernels on)."""
    if not (fused and _last_layer_iqn(critic) and fused_iqn_applies(hidden, taus, critic.cosine.weight)):
        return critic.quantiles_at(hidden, taus)
    lead, count = hidden.shape[:-1], taus.shape[-1]
    features = (hidden * critic.head.weight[0]).reshape(-1, hidden.shape[-1])  # [B, H]: w * h
    taus = taus.expand(*lead, count).reshape(features.shape[0], count)
    z = fused_iqn_head(features, taus, critic.cosine.weight, critic.cosine.bias)
    return (z + critic.head.bias).view(*lead, count)


def quantiles(critic, observation: torch.Tensor, action: torch.Tensor, taus=None, num_taus: int = 32, *,
              fused: bool):
    """``critic.quantiles(observation, action, taus, num_taus)``: ``(z [*B, T], taus)``, an IQN critic's torso on plain
    tensors (``_hidden``) and its head on the kernel where ``quantiles_at`` takes it (the fractions drawn as
    ``IQNCritic.quantiles`` draws them)."""
    if not _last_layer_iqn(critic):
        return critic.quantiles(observation, action, taus=taus, num_taus=num_taus)
    hidden = _hidden(critic, observation, action)
    if taus is None:
        taus = torch.rand(*hidden.shape[:-1], num_taus, device=hidden.device)
    return quantiles_at(critic, hidden, taus, fused), taus


def _head_inputs(critic, observation: torch.Tensor, action: torch.Tensor):
    """What ``fused_iqn_heads`` takes of the critic's current parameters at ``(s, a)`` ``[B, obs], [B, A]``:
    ``((w * h [B, H], embedding weight, embedding bias), head bias)``, or ``None`` where the kernel does not serve
    this critic there (``quantiles_at``'s conditions)."""
    if not _last_layer_iqn(critic):
        return None
    hidden = _hidden(critic, observation, action)
    # (the fractions are drawn after this: fp32 on hidden's device without gradient, what hidden stands for)
    if hidden.dim() != 2 or not fused_iqn_applies(hidden, hidden.detach(), critic.cosine.weight):
        return None
    return (hidden * critic.head.weight[0], critic.cosine.weight, critic.cosine.bias), critic.head.bias


def lagged_quantiles(loss, network, next_obs: torch.Tensor, a_star: torch.Tensor, num_taus: int):
    """The quantiles of theta1 and theta2 of ``loss`` (a ``QuantileQTOptLoss``, whose critic network is ``network``)
    at ``(s', a*)`` at the same ``num_taus`` fresh fractions, ``(z1, z2)`` ``[B, N']``, from one kernel pass (the
    cosines computed once); ``None`` where the kernel does not take the critic (the loss then makes the two passes
    itself). Call it under ``ExplorationType.RANDOM``, where the backend's kernels are on (``Backend.fused``)."""
    if not _last_layer_iqn(network):  # (before any parameter swap: a QR critic's target is two torch passes)
        return None
    with loss.params_in(loss.target_value_network_params):
        target = _head_inputs(network, next_obs, a_star)
    if target is None:
        return None
    with loss.params_in(loss.lagged_value_network_params):
        lagged = _head_inputs(network, next_obs, a_star)
    taus = torch.rand(next_obs.shape[0], num_taus, device=next_obs.device)  # (as quantiles draws them)
    z1, z2 = fused_iqn_heads(taus, [target[0], lagged[0]])
    return z1 + target[1], z2 + lagged[1]


def fused_quantile_huber_loss(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor,
                              kappa: float = 1.0) -> torch.Tensor | None:
    """``objectives.functional.quantile_huber_loss`` ``[B]`` on the kernel where it runs (``fused_quantile_applies``),
    else ``None``. (This module imports nothing of ``objectives``, whose losses reach it through their backend.)"""
    return fused_quantile_huber(pred, target, taus, kappa) if fused_quantile_applies(pred, target, taus) else None
