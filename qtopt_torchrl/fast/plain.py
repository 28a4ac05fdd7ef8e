"""A ReLU MLP critic's pass on plain tensors: its layers as a list (``plain_layers``) and the forward pass over them
(``plain_forward``), one ``addmm`` a layer, with the hidden outputs a hand-written backward needs; ``q_value``, a
plain critic's Q in the losses (``Backend.q``); and ``relu_mlp``, the one test of whether a critic is such an MLP.

What the fast scorers (``fast.scorers``), the fused kernel's scorer (``fast.scorers.fused_scorer``), IQN's torso
(``fast.quantile``) and ``fast.update.PlainUpdate`` run on: it reads a critic's ``state_layer``, ``action_layer``,
``torso`` and ``head`` (``modules.critic.MLPCritic``'s layout) and nothing else, so it serves any critic with that
layout, a ReLU torso and a linear head. ``fast.update.PlainUpdate`` also takes DDPG's critic
(``modules.critic.LateActionCritic``): a ReLU trunk over the state, then such an MLP over the trunk's features and
the action; its tensors are the trunk's weights and biases, then the MLP's (``plain_layers``), and ``plain_trunk``
says how many are the trunk's.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn


def plain_layers(critic: nn.Module, params=None, head: bool = True) -> list[torch.Tensor]:
    """A ReLU critic's tensors in ``plain_forward``'s order: the state layer's weight and bias,
    the action layer's weight, each torso layer's weight and bias, the head's weight and bias (not with
    ``head=False``: ``plain_features``'s); from ``params`` (a TensorDict of the critic's parameters, or of its
    ``critic_module``'s: theta, theta1, theta2 of a loss) where given, else the module's own."""
    if hasattr(critic, "state_trunk"):  # (LateActionCritic: the trunk's tensors, then its action head's)
        trunk = [(str(i), m) for i, m in enumerate(critic.state_trunk) if type(m) is nn.Linear]
        if params is not None and "module" in params.keys() and "state_trunk" not in params.keys():
            params = params.get("module")
        if params is None:
            tensors = [t for _, m in trunk for t in (m.weight, m.bias)]
        else:
            tensors = [params["state_trunk", i, w] for i, _ in trunk for w in ("weight", "bias")]
        return [*tensors, *plain_layers(critic.action_head, None if params is None else params["action_head"], head)]
    if params is None:
        layers = [m for m in critic.torso if type(m) is nn.Linear]
        body = [critic.state_layer.weight, critic.state_layer.bias, critic.action_layer.weight,
                *(t for m in layers for t in (m.weight, m.bias))]
        return [*body, critic.head.weight, critic.head.bias] if head else body
    if "module" in params.keys() and "state_layer" not in params.keys():  # (a TensorDictModule's: critic_module)
        params = params.get("module")
    names = [str(i) for i, m in enumerate(critic.torso) if type(m) is nn.Linear]
    keys = [("state_layer", "weight"), ("state_layer", "bias"), ("action_layer", "weight"),
            *((("torso", n, w) for n in names for w in ("weight", "bias"))), ("head", "weight"), ("head", "bias")]
    return [params[key] for key in (keys if head else keys[:-2])]


def plain_forward(layers: Sequence[torch.Tensor], observation: torch.Tensor, action: torch.Tensor, trunk: int = 0):
    """Q ``[B, 1]`` of a plain ReLU critic (``plain_layers``) over ``[B, obs]``, ``[B, A]``, with each hidden
    layer's output ``[B, H]`` (what a backward needs): one ``addmm`` per layer, the action half and the
    ReLUs in place. The module chain's dozen calls and separate adds cost as much as its matmuls at the 256
    states a target re-scores (0.208 against 0.188 ms); the arithmetic is the same but for the order of
    one add. ``trunk``: how many of ``layers`` are a state trunk's (``plain_trunk``), run over the observation
    first; their outputs lead the hidden list."""
    *body, head_weight, head_bias = layers
    features = []
    for weight, bias in zip(body[:trunk:2], body[1:trunk:2]):
        observation = torch.addmm(bias, observation, weight.t()).relu_()
        features.append(observation)
    hidden = features + plain_features(body[trunk:], observation, action)
    return torch.addmm(head_bias, hidden[-1], head_weight.t()), hidden


def plain_features(layers: Sequence[torch.Tensor], observation: torch.Tensor, action: torch.Tensor) -> list[torch.Tensor]:
    """Each hidden layer's output ``[B, H]`` of a plain ReLU torso (``plain_layers(..., head=False)``) over ``[B, obs]``,
    ``[B, A]``; the last is what a critic's head reads (an IQN critic's embedding multiplies it)."""
    state_weight, state_bias, action_weight, *torso = layers
    x = torch.addmm(state_bias, observation, state_weight.t()).addmm_(action, action_weight.t()).relu_()
    hidden = [x]
    for weight, bias in zip(torso[::2], torso[1::2]):
        x = torch.addmm(bias, x, weight.t()).relu_()
        hidden.append(x)
    return hidden


def relu_mlp(critic: nn.Module, value: bool = False) -> bool:
    """Whether ``critic`` is a ReLU MLP as this module computes one: ``modules.critic.MLPCritic``'s layout, a linear
    ``state_layer`` and ``action_layer`` and a ``torso`` of linear layers and ReLUs only (any head: its hidden
    features are ``plain_features``', what the fast scorers and IQN's torso compute; its score is ``score_head``'s to
    say). With ``value``, also that its Q is that torso's plain linear ``head``, as ``plain_forward`` computes it: an
    ``MLPCritic`` itself (a subclass may compute another Q from the same layers) with an ``nn.Linear`` head (a noisy
    head samples its weights): what ``q_value`` and ``fast.update.PlainUpdate`` take."""
    torso = getattr(critic, "torso", None)
    layers = (getattr(critic, "state_layer", None), getattr(critic, "action_layer", None))
    if not (all(type(m) is nn.Linear for m in layers)
            and isinstance(torso, nn.Sequential) and all(type(m) in (nn.Linear, nn.ReLU) for m in torso)):
        return False
    if not value:
        return True
    from qtopt_torchrl.modules.critic import MLPCritic  # (deferred: modules imports this package's backend)

    return type(critic) is MLPCritic and type(critic.head) is nn.Linear


def plain_trunk(critic: nn.Module) -> int | None:
    """How many of ``plain_layers(critic)`` are a state trunk's: 0 for a plain ReLU MLP (``relu_mlp(critic,
    value=True)``), twice the trunk's linear layers for a ``LateActionCritic`` of a ReLU trunk and such an MLP head;
    ``None`` for any other critic (``fast.update.PlainUpdate`` takes these two)."""
    if relu_mlp(critic, value=True):
        return 0
    from qtopt_torchrl.modules.critic import LateActionCritic  # (deferred, as relu_mlp's)

    if type(critic) is not LateActionCritic or not relu_mlp(critic.action_head, value=True):
        return None
    trunk = critic.state_trunk
    if not (isinstance(trunk, nn.Sequential) and [type(m) for m in trunk] == [nn.Linear, nn.ReLU] * (len(trunk) // 2)):
        return None
    return len(trunk)  # (a weight and a bias per Linear-ReLU pair)


def q_value(network: nn.Module, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``network(observation, action)`` ``[B, 1]``, on ``plain_forward`` over the network's current tensors where it is
    a plain critic (``relu_mlp(network, value=True)``) and the batch is flat (``[B, obs]``, ``[B, A]``). The module
    chain's dozen calls cost as much as its matmuls at a batch of 256: 0.39 against 0.32 ms without gradient (the
    targets' re-scores), 1.43 against 1.25 with the backward (the loss). The arithmetic is the same but for the order
    of one add."""
    if observation.dim() == 2 and action.dim() == 2 and relu_mlp(network, value=True):
        return plain_forward(plain_layers(network), observation, action)[0]
    return network(observation, action)
