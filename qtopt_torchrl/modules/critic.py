"""Critics Q(s, a) for QT-Opt (the *DNN model* block of the paper's Fig. 1).

Every critic follows one contract, whatever its head: ``critic(observation, action)`` returns a
scalar ``state_action_value`` of shape ``[*batch, 1]`` (or ``[*batch, S, 1]`` when the action
carries an extra CEM sample dimension ``S``). The CEM actor only ever sees that scalar.

The first layer of an MLP over ``concat(s, a)`` is ``W_s s + W_a a + b``. Splitting it that way is
exact, and lets the state half be computed once per state and broadcast over the CEM samples:
``embed_state(s)`` returns ``W_s s + b`` and ``value_from_embedding(e, a)`` finishes the pass.

``scorer(s, dtype)`` is what the CEM calls: a closure that scores ``[B, S, A]`` candidates. In bf16 it
casts the weights once per call (autocast would cast them at every layer of every iteration), runs
the action layer and torso in bf16 with in-place adds and activations, and the scalar head in fp32:
a bf16 output would round Q to 3 significant digits, coarser than the differences between
candidate actions once Q is large (e.g. steps 0.25 apart at Q = 50).
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import nn
from tensordict.nn import TensorDictModule
from torch.nn import functional as F
from torchrl.modules import NoisyLinear


class MLPCritic(nn.Module):
    """Scalar critic ``Q(s, a)``: an MLP over ``(observation, action)`` with a split first layer.

    Args:
        observation_dim: size of the flat observation vector.
        action_dim: size of the flat action vector.
        hidden_sizes: widths of the hidden layers (QT-Opt-sized default: 256, 256).
        activation: activation class between layers.
        noisy_sigma: if set, the last layer is TorchRL's factorised-Gaussian ``NoisyLinear`` with this
            initial std (the paper's noisy nets: 0.01 on-policy, 0.05 mixed). Its noise is on under
            ``ExplorationType.RANDOM`` (acting, loss) and off under ``DETERMINISTIC`` (evaluation).
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        activation: type[nn.Module] = nn.ReLU,
        noisy_sigma: float | None = None,
    ):
        super().__init__()
        hidden_sizes = list(hidden_sizes)
        if not hidden_sizes or min(hidden_sizes) <= 0:
            raise ValueError(f"critic hidden sizes must be positive, got {hidden_sizes}")
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.state_layer = nn.Linear(observation_dim, hidden_sizes[0])
        self.action_layer = nn.Linear(action_dim, hidden_sizes[0], bias=False)
        layers: list[nn.Module] = [activation()]
        for n_in, n_out in zip(hidden_sizes[:-1], hidden_sizes[1:]):
            layers += [nn.Linear(n_in, n_out), activation()]
        self.torso = nn.Sequential(*layers)
        if noisy_sigma is None:
            self.head = nn.Linear(hidden_sizes[-1], 1)
        else:
            self.head = NoisyLinear(hidden_sizes[-1], 1, std_init=noisy_sigma)

    def embed_state(self, observation: torch.Tensor) -> torch.Tensor:
        """State half of the first layer: ``[*B, obs] -> [*B, H]``."""
        return self.state_layer(observation)

    def features(self, state_embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Last hidden features. ``state_embedding [*B, H]``, ``action [*B, A]`` or ``[*B, S, A]``."""
        if action.dim() == state_embedding.dim() + 1:  # CEM samples: broadcast the state half
            state_embedding = state_embedding.unsqueeze(-2)
        return self.torso(state_embedding + self.action_layer(action))

    def value_from_embedding(self, state_embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``Q`` from a precomputed state embedding: ``[*B, (S,) 1]``."""
        return self.head(self.features(state_embedding, action))

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.value_from_embedding(self.embed_state(observation), action)

    def scorer(
        self, observation: torch.Tensor, dtype: torch.dtype | None = None
    ) -> Callable[[torch.Tensor], torch.Tensor]:
        """A CEM scorer for states ``observation [B, obs]``: ``actions [B, S, A] -> Q [B, S]`` (fp32).

        Args:
            observation: the states; their half of the first layer is computed here, once.
            dtype: ``None`` for fp32, or a low-precision dtype (bf16) for the action layer and torso.
        """
        embedding = self.embed_state(observation).unsqueeze(-2)  # [B, 1, H], fp32
        dtype = dtype or embedding.dtype
        action_weight = self.action_layer.weight.to(dtype)
        torso = [
            (m.weight.to(dtype), m.bias.to(dtype)) if isinstance(m, nn.Linear) else m for m in self.torso
        ]
        embedding = embedding.to(dtype)

        def score(actions: torch.Tensor) -> torch.Tensor:
            x = F.linear(actions.to(dtype), action_weight)  # [B, S, H]
            x += embedding
            for layer in torso:
                if isinstance(layer, tuple):
                    x = F.linear(x, *layer)
                elif isinstance(layer, nn.ReLU):
                    x.relu_()
                else:
                    x = layer(x)
            return F.linear(x.float(), self.head.weight, self.head.bias).squeeze(-1)  # noisy or not

        return score


def critic_module(
    network: nn.Module,
    observation_key="observation",
    action_key="action",
    value_key="state_action_value",
) -> TensorDictModule:
    """The critic as a TensorDict module: ``(observation, action) -> state_action_value``."""
    return TensorDictModule(network, in_keys=[observation_key, action_key], out_keys=[value_key])


def network_of(critic: nn.Module) -> nn.Module:
    """The tensor-level network of a critic (unwraps a ``TensorDictModule``)."""
    return critic.module if isinstance(critic, TensorDictModule) else critic
