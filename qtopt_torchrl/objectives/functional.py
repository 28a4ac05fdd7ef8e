"""Element-wise losses of TD errors ``delta = Q(s, a) - y``, as plain functions.

Each returns a tensor of the shape of ``delta``; the loss modules average it (with importance
weights when replay is prioritized) and use its magnitude as the priority.
"""
from __future__ import annotations

import torch


def huber_element(delta: torch.Tensor, kappa: float = 1.0) -> torch.Tensor:
    """Huber loss ``0.5 d^2`` if ``|d| <= kappa`` else ``kappa (|d| - 0.5 kappa)``, element-wise."""
    return torch.nn.functional.huber_loss(delta, torch.zeros_like(delta), reduction="none", delta=kappa)


def mse_element(delta: torch.Tensor) -> torch.Tensor:
    """Squared error ``0.5 d^2`` (the 1/2 keeps its gradient equal to Huber's inside kappa)."""
    return 0.5 * delta.pow(2)


ELEMENT_LOSSES = {"huber": huber_element, "mse": mse_element}
