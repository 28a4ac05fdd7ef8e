"""The element losses by name (``loss.name``): the one list the losses compute from and the config checks read.

An element loss maps the TD errors to per-sample losses, in the two forms the critic losses need: ``element``
for a scalar critic's errors ``d [B]`` (``QTOptLoss``) and ``quantile`` for a distributional critic's quantiles
against target samples (``QuantileQTOptLoss``; ``None`` where it has no quantile form: refused with such a
critic). A ``normaliser`` makes the loss ``mean / lambda`` (PAL), which corrects for prioritized sampling by
itself: importance weights are refused, and so is ``replay=per``. Both forms take ``kappa`` and ``alpha``
(``loss.kappa``, ``loss.alpha``); the quantile form also the loss's backend (``fast.Backend``: the quantile Huber
loss is its ``quantile_huber``, on the fused kernel where that runs). The maths lives in ``functional.py``.

A new element loss is a ``register_element_loss`` call here (its functions in ``functional.py``) and a
``conf/loss/<name>.yaml``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from qtopt_torchrl.objectives.functional import (
    huber_element,
    mse_element,
    pal_element,
    pal_lambda,
    quantile_pal_loss,
)

Tensor = torch.Tensor


@dataclass(frozen=True)
class ElementLoss:
    """One element loss in both forms.

    Args:
        name: its ``loss.name``.
        element: ``(d [B], kappa, alpha) -> [B]``, the per-sample loss of a scalar critic's TD errors.
        quantile: ``(pred [B, N], target [B, M], taus [B, N] or [N], kappa, alpha, backend) -> ([B], lambda or
            None)``, the per-sample loss of a distributional critic (``backend``: the loss's ``fast.Backend``, for
            the computations it offers); ``None``: it has no quantile form.
        normaliser: ``(d [B], kappa, alpha) -> lambda``, detached: the loss is ``mean / lambda`` (PAL); ``None``:
            the importance-weighted mean.
    """

    name: str
    element: Callable[[Tensor, float, float], Tensor]
    quantile: Callable[..., tuple[Tensor, Tensor | None]] | None = None
    normaliser: Callable[[Tensor, float, float], Tensor] | None = None

    @property
    def corrects_sampling(self) -> bool:
        """Whether it corrects for prioritized sampling itself (then importance weights would correct twice)."""
        return self.normaliser is not None


ELEMENT_LOSSES: dict[str, ElementLoss] = {}


def register_element_loss(name: str, element, quantile=None, normaliser=None) -> ElementLoss:
    """Make ``loss.name=name`` compute with these functions (see ``ElementLoss``)."""
    if name in ELEMENT_LOSSES:
        raise ValueError(f"loss.name={name!r} is registered twice")
    ELEMENT_LOSSES[name] = ElementLoss(name, element, quantile, normaliser)
    return ELEMENT_LOSSES[name]


def element_loss(name: str) -> ElementLoss:
    """The element loss ``loss.name=name``; a ``ValueError`` naming the registered ones otherwise."""
    if name not in ELEMENT_LOSSES:
        raise ValueError(f"loss.name must be one of {', '.join(ELEMENT_LOSSES)}, got {name!r}")
    return ELEMENT_LOSSES[name]


register_element_loss(  # QT-Opt's; the quantile Huber loss of QR-DQN and IQN (functional.quantile_huber_loss)
    "huber",
    element=lambda d, kappa, alpha: huber_element(d, kappa),
    quantile=lambda pred, target, taus, kappa, alpha, backend: (backend.quantile_huber(pred, target, taus, kappa),
                                                                None),
)
register_element_loss("mse", element=lambda d, kappa, alpha: mse_element(d))  # 0.5 d^2: no quantile form
register_element_loss(  # Fujimoto et al. 2020; the quantile PAL of the paper's Eq. 3
    "pal",
    element=lambda d, kappa, alpha: pal_element(d, alpha, kappa),
    quantile=lambda pred, target, taus, kappa, alpha, backend: quantile_pal_loss(pred, target, taus, alpha, kappa),
    normaliser=lambda d, kappa, alpha: pal_lambda(d, alpha, kappa),
)
