"""``LayerNormCritic``: the scalar MLP critic with LayerNorm before each hidden ReLU (issue 20's critic normalisation).

Normalising the hidden pre-activations bounds how far the critic can extrapolate to the actions CEM proposes
and keeps the features' scale fixed while the targets move (Ball et al. 2023, Nauman et al. 2024 use it to
stabilise off-policy critics). The layer is ``relu(LN(W_s s + W_a a + b))``, then ``relu(LN(W h + b))`` per
torso layer, then a linear head. It is not a plain ReLU critic (``critic.is_plain``): the fused kernel and
``PlainUpdate`` do not take it, and its CEM scorer runs the module itself, in fp32 (``dtype`` is ignored).
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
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
        self._relu_torso = False  # (forward takes the module path, not plain_forward)

    def scorer(self, observation: torch.Tensor, dtype: torch.dtype | None = None) -> Callable[[torch.Tensor], torch.Tensor]:
        """A CEM scorer ``actions [B, S, A] -> Q [B, S]`` over the module. With ``dtype`` bf16 on CPU the
        linear layers run under autocast (oneDNN, AMX where present; LayerNorm stays fp32) and the head in
        fp32, since a bf16 Q would keep 3 significant digits; otherwise all in fp32."""
        embedding = self.embed_state(observation)
        low_precision = dtype == torch.bfloat16 and observation.device.type == "cpu"

        def score(actions):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=low_precision):
                features = self.features(embedding, actions)
            return self.head(features.float()).squeeze(-1)

        return score
