"""``QuantileQTOptLoss``: QT-Opt's clipped double Q for distributional critics (Q2-Opt, Bodnar et al. 2020).

With ``a* = CEM argmax_a score_theta1(s', a)`` (the critic's risk score), both lagged targets give a
return distribution at ``a*`` (at the same fractions); per sample the one with the lower mean is
kept, the distributional reading of ``min(Q_theta1, Q_theta2)`` (taking whole distributions keeps a
valid quantile function, which an element-wise min of two sets of samples need not be). Then
``y_j = r + gamma * (1 - terminated) * z_j(s', a*)`` (``functional.lower_mean_target``) and the loss is
the quantile Huber loss (or the quantile PAL of the paper's Eq. 3) between the online critic's quantiles
and ``y``.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from qtopt_torchrl.modules.critic import network_of
from qtopt_torchrl.objectives.elements import element_loss
from qtopt_torchrl.objectives.functional import lower_mean_target
from qtopt_torchrl.objectives.qtopt import QTOptLoss, weighted_mean


class QuantileQTOptLoss(QTOptLoss):
    """QT-Opt loss over return distributions (``QRCritic`` or ``IQNCritic``).

    Args:
        critic, action_low, action_high, cem, gamma, precision, backend: as ``QTOptLoss``.
        loss_function: an element loss with a quantile form (``objectives.elements``: ``huber``, the quantile
            Huber loss, or ``pal``, the quantile PAL).
        kappa: threshold of the element loss (default 1; Q2-Opt used 0.002 on [0, 1] rewards).
        pal_alpha: PAL's exponent.
        num_taus: N, fractions of the online prediction (IQN: sampled; QR: its fixed N).
        num_target_taus: N', samples of the target distribution (IQN: sampled; QR: its fixed N).
    """

    def __init__(self, critic, action_low, action_high, *, num_taus: int = 32, num_target_taus: int = 32, **kwargs):
        name = kwargs.get("loss_function", "huber")
        if element_loss(name).quantile is None:
            raise ValueError(f"loss.name={name} has no quantile form: use loss=huber or loss=pal with a distributional agent")
        super().__init__(critic, action_low, action_high, **kwargs)
        self.num_taus, self.num_target_taus = num_taus, num_target_taus

    # compute_target is QTOptLoss's: a* of theta1 (the CEM or the search), then these two steps.
    def target_values(self, next_obs: torch.Tensor, action: torch.Tensor, q1=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Step 3: theta1's and theta2's return distributions at ``(s', a*)``, ``[B, N']`` samples each at the
        same fractions (IQN's kernel draws both in one pass where the backend runs it)."""
        network, backend = network_of(self.value_network), self.backend
        both = backend.lagged_quantiles(self, network, next_obs, action, self.num_target_taus)
        if both is not None:
            return both
        with self.params_in(self.target_value_network_params):
            z1, taus = backend.quantiles(network, next_obs, action, num_taus=self.num_target_taus)
        with self.params_in(self.lagged_value_network_params):
            z2, _ = backend.quantiles(network, next_obs, action, taus=taus)
        return z1, z2

    @staticmethod
    def combine(reward, terminated, discount, first, second) -> torch.Tensor:
        """Step 4: the lower-mean distribution's samples ``y [B, N']`` (``functional.lower_mean_target``)."""
        return lower_mean_target(reward, terminated, discount, first, second)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        target = tensordict.get(k.target_value, None)
        if target is None:
            target = self.compute_target(tensordict)
        with self.params_in(self.value_network_params):
            z, taus = self.backend.quantiles(network_of(self.value_network), tensordict.get(k.observation),
                                             tensordict.get(k.action), num_taus=self.num_taus)
        element, lam = self.element_form.quantile(z, target, taus, self.kappa, self.pal_alpha, self.backend)
        loss = weighted_mean(element, tensordict.get(k.priority_weight, None), lam, self.loss_function)
        q = z.detach().mean(-1)
        tensordict.set(k.value, q.unsqueeze(-1))
        tensordict.set(k.priority, element.detach().abs().unsqueeze(-1))  # per-sample loss (Rainbow)
        return TensorDict({"loss_value": loss, "q_mean": q.mean(), "target_mean": target.mean()}, batch_size=[])
