"""``LayerNormCritic``: the scalar MLP critic with LayerNorm before each hidden ReLU (issue 20's critic normalisation).

Normalising the hidden pre-activations bounds how far the critic can extrapolate to the actions CEM proposes
and keeps the features' scale fixed while the targets move (Ball et al. 2023, Nauman et al. 2024 use it to
stabilise off-policy critics). The layer is ``relu(LN(W_s s + W_a a + b))``, then ``relu(LN(W h + b))`` per
torso layer, then a linear head. Its torso is not a ReLU MLP's, so the fast scorers and ``PlainUpdate``
(``qtopt_torchrl.fast``) do not take it: the CEM scores it with ``MLPCritic.scorer``, the module itself (bf16 under
autocast on CPU, the head in fp32).
"""
from __future__ import annotations

from typing import Sequence

from torch import nn

from qtopt_torchrl.modules.critic import MLPCritic


class LayerNormCritic(MLPCritic):
    """``MLPCritic`` with ``nn.LayerNorm`` on every hidden pre-activation.

    Args:
        observation_dim, action_dim, hidden_sizes, noisy_sigma: as ``MLPCritic``.
    """

    def __init__(self, observation_dim: int, action_dim: int, hidden_sizes: Sequence[int] = (256, 256),
                 noisy_sigma: float | None = None):
        super().__init__(observation_dim, action_dim, hidden_sizes, noisy_sigma=noisy_sigma)
        hidden_sizes = list(hidden_sizes)
        layers: list[nn.Module] = [nn.LayerNorm(hidden_sizes[0]), nn.ReLU()]
        for n_in, n_out in zip(hidden_sizes[:-1], hidden_sizes[1:]):
            layers += [nn.Linear(n_in, n_out), nn.LayerNorm(n_out), nn.ReLU()]
        self.torso = nn.Sequential(*layers)
