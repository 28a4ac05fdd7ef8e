"""Element-wise losses of TD errors ``delta = Q(s, a) - y``, as plain functions.

The ``*_element`` functions return a tensor of the shape of ``delta``; the loss modules average it
(with importance weights when replay is prioritized) and use it as the priority.
"""
from __future__ import annotations

import torch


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
