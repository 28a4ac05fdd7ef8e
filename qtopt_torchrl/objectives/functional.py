"""The Bellman targets and the element-wise losses of TD errors ``delta = Q(s, a) - y``, as plain functions.

The targets' last step is written here once, for every path that computes one (``QTOptLoss.compute_target``,
which ``QuantileQTOptLoss`` shares, and ``PlainUpdate``): ``clipped_double_q_target`` for scalar critics,
``lower_mean_target`` for distributional ones.

The ``*_element`` functions return a tensor of the shape of ``delta``; the loss modules average it
(with importance weights when replay is prioritized) and use it as the priority.
"""
from __future__ import annotations

import torch


def clipped_double_q_target(
    reward: torch.Tensor, terminated: torch.Tensor, gamma: float | torch.Tensor, q1: torch.Tensor, q2: torch.Tensor
) -> torch.Tensor:
    """QT-Opt's clipped double-Q target (Kalashnikov et al. 2018, section 4.2; Fujimoto et al. 2018's clip):
    ``y = r + gamma (1 - terminated) min(Q_theta1, Q_theta2)(s', a*)``, ``a*`` the CEM argmax over theta1.

    Args:
        reward: ``r`` ``[B]``.
        terminated: ``[B]`` as float, 1 where ``s'`` is terminal (truncation still bootstraps).
        gamma: the discount, or ``[B]`` per-transition discounts (``gamma^m`` of an m-step return).
        q1, q2: ``Q_theta1(s', a*)`` and ``Q_theta2(s', a*)`` ``[B]`` (theta1 Polyak, theta2 lagged).
    Returns ``y`` ``[B]``.
    """
    return reward + gamma * (1.0 - terminated) * torch.minimum(q1, q2)


def lower_mean_target(
    reward: torch.Tensor, terminated: torch.Tensor, gamma: float | torch.Tensor, z1: torch.Tensor, z2: torch.Tensor
) -> torch.Tensor:
    """The distributional reading of the clipped double Q (Q2-Opt, Bodnar et al. 2020): per sample, of the two
    lagged target distributions at ``a*`` the one with the lower mean, ``z = z1 if mean(z1) <= mean(z2)
    else z2``, and ``y_j = r + gamma (1 - terminated) z_j``. Whole distributions are kept (an element-wise
    min of two sets of samples need not be a quantile function).

    Args:
        reward: ``r`` ``[B]``.
        terminated: ``[B]`` as float, 1 where ``s'`` is terminal.
        gamma: the discount, or ``[B]`` per-transition discounts.
        z1, z2: samples (quantiles) of theta1's and theta2's return distributions at ``(s', a*)`` ``[B, N']``,
            at the same fractions.
    Returns the target samples ``y`` ``[B, N']``.
    """
    lower = (z1.mean(-1) <= z2.mean(-1)).unsqueeze(-1)  # [B, 1]
    if isinstance(gamma, torch.Tensor):
        gamma = gamma.reshape(-1, 1)
    return reward.unsqueeze(-1) + gamma * (1.0 - terminated.unsqueeze(-1)) * torch.where(lower, z1, z2)


def huber_element(delta: torch.Tensor, kappa: float = 1.0) -> torch.Tensor:
    """Huber loss ``0.5 d^2`` if ``|d| <= kappa`` else ``kappa (|d| - 0.5 kappa)``, element-wise."""
    return torch.nn.functional.huber_loss(delta, torch.zeros_like(delta), reduction="none", delta=kappa)


def mse_element(delta: torch.Tensor) -> torch.Tensor:
    """Squared error ``0.5 d^2`` (the 1/2 keeps its gradient equal to Huber's inside kappa)."""
    return 0.5 * delta.pow(2)


def pal_element(delta: torch.Tensor, alpha: float = 0.4, kappa: float = 1.0) -> torch.Tensor:
    """PAL's element loss (Fujimoto et al. 2020), before the ``1 / lambda`` normalisation.

    ``kappa**alpha * 0.5 * d**2`` if ``|d| < kappa``, else ``kappa * |d|**(1 + alpha) / (1 + alpha)``:
    quadratic near zero and continuous with matching slope at ``|d| = kappa``.
    """
    abs_delta = delta.abs()
    return torch.where(
        abs_delta < kappa,
        kappa**alpha * 0.5 * delta.pow(2),
        kappa * abs_delta.pow(1.0 + alpha) / (1.0 + alpha),
    )


def pal_lambda(delta: torch.Tensor, alpha: float = 0.4, kappa: float = 1.0) -> torch.Tensor:
    """PAL's normaliser ``lambda = mean(max(|d|, kappa)**alpha)``, detached (the paper's Eq. 3 with
    the exponent that the official code and the unbiasedness argument have)."""
    return delta.detach().abs().clamp_min(kappa).pow(alpha).mean()


def pal_loss(delta: torch.Tensor, alpha: float = 0.4, kappa: float = 1.0) -> torch.Tensor:
    """PAL of a 1-D tensor of TD errors: ``mean(pal_element(delta)) / lambda`` (a scalar).

    Under uniform sampling its expected gradient equals that of LAP's prioritized, importance-
    weighted Huber loss (priorities ``max(|d|, kappa)**alpha``), up to the constant ``lambda``.
    """
    return pal_element(delta, alpha, kappa).mean() / pal_lambda(delta, alpha, kappa)


def _check_pairs(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor) -> None:
    if pred.dim() != 2 or target.dim() != 2 or pred.shape[0] != target.shape[0]:
        raise ValueError(f"expected pred [B, N] and target [B, M], got {tuple(pred.shape)} and {tuple(target.shape)}")
    if taus.shape not in (pred.shape, pred.shape[-1:]):
        raise ValueError(f"taus must be [B, N] or [N] for pred {tuple(pred.shape)}, got {tuple(taus.shape)}")


def _pairwise(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor):
    """``u = target_j - pred_i`` ``[B, N, M]`` and the asymmetric weight ``|tau_i - 1{u < 0}|``."""
    _check_pairs(pred, target, taus)
    u = target.unsqueeze(-2) - pred.unsqueeze(-1)  # [B, N, M]
    weight = (taus.expand_as(pred).unsqueeze(-1) - (u.detach() < 0).float()).abs()
    return u, weight


def quantile_huber_loss(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor, kappa: float = 1.0) -> torch.Tensor:
    """Quantile Huber loss per sample (Dabney et al. 2018): ``[B]``.

    ``rho = |tau - 1{u < 0}| * L_kappa(u) / kappa`` with ``u = target_j - pred_i``, summed over the N
    predicted quantiles and averaged over the M target samples. As ``kappa -> 0`` it tends to the
    pinball (quantile regression) loss ``|tau - 1{u < 0}| * |u|``.

    Args:
        pred: predicted quantiles ``[B, N]`` at fractions ``taus``.
        target: target samples ``[B, M]`` (no gradient is taken through them by the callers).
        taus: fractions of ``pred``, ``[B, N]`` (sampled, IQN) or ``[N]`` (fixed, QR).
        kappa: Huber threshold (Q2-Opt: 0.002 on [0, 1] rewards).

    (A fast backend computes it on the fused kernel, where that runs: ``fast.Backend.quantile_huber``.)
    """
    u, weight = _pairwise(pred, target, taus)
    return (weight * huber_element(u, kappa) / kappa).mean(-1).sum(-1)


def quantile_pal_loss(
    pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor, alpha: float = 0.4, kappa: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Quantile PAL (the paper's Eq. 3): ``rho = |tau - 1{u < 0}| * PAL(u)``.

    Returns ``(per-sample loss [B], lambda)``: the scalar loss is ``per_sample.mean() / lambda`` with
    ``lambda = mean(max(|u|, kappa)**alpha)`` over all pairs, detached.
    """
    u, weight = _pairwise(pred, target, taus)
    per_sample = (weight * pal_element(u, alpha, kappa)).mean(-1).sum(-1)
    return per_sample, pal_lambda(u, alpha, kappa)
