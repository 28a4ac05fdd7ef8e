"""Distortion risk measures beta: [0, 1] -> [0, 1] over quantile fractions (Dabney et al. 2018, IQN).

A critic scores an action by ``E_{tau ~ U[0, 1]} Z(beta(tau))``: IQN evaluates its quantile function at
distorted sampled fractions. A QR critic's quantiles sit on fixed bins ``[i/N, (i+1)/N]``; the same
expectation weights quantile i by ``beta^-1((i+1)/N) - beta^-1(i/N)`` (substitute ``u = beta(tau)``), with
``beta^-1`` inverted numerically. ``neutral`` (``beta(tau) = tau``) is the paper's choice.
"""
from __future__ import annotations

import torch

RISKS = ("neutral", "cvar", "wang", "cpw", "pow")


def distort(tau: torch.Tensor, risk: str = "neutral", eta: float = 0.0) -> torch.Tensor:
    """``beta(tau)`` for the named distortion.

    Args:
        tau: fractions in [0, 1], any shape.
        risk: ``neutral``; ``cvar`` (``eta * tau``, eta in (0, 1]: the lower eta-tail);
            ``wang`` (``Phi(Phi^-1(tau) + eta)``: eta < 0 averse, > 0 seeking);
            ``cpw`` (``tau^eta / (tau^eta + (1 - tau)^eta)^(1/eta)``, Tversky-Kahneman, eta ~ 0.71);
            ``pow`` (eta >= 0: ``tau^(1/(1+eta))``; eta < 0: ``1 - (1 - tau)^(1/(1+|eta|))``).
        eta: the distortion's parameter.
    """
    if risk == "neutral":
        return tau
    if risk == "cvar":
        return eta * tau
    if risk == "wang":
        normal = torch.distributions.Normal(0.0, 1.0)
        inner = normal.icdf(tau.clamp(1e-6, 1 - 1e-6)) + eta
        return normal.cdf(inner)
    if risk == "cpw":
        t = tau.pow(eta)
        return t / (t + (1 - tau).pow(eta)).pow(1.0 / eta)
    if risk == "pow":
        exponent = 1.0 / (1.0 + abs(eta))
        return tau.pow(exponent) if eta >= 0 else 1 - (1 - tau).pow(exponent)
    raise ValueError(f"agent.risk must be one of {', '.join(RISKS)}, got {risk!r}")


def check_risk(risk: str, eta: float) -> None:
    """Raise ``ValueError`` naming the key for an unknown risk or an out-of-range eta."""
    if risk not in RISKS:
        raise ValueError(f"agent.risk={risk!r} is not one of {', '.join(RISKS)}")
    if risk == "cvar" and not 0.0 < eta <= 1.0:
        raise ValueError(f"agent.risk_eta={eta} must be in (0, 1] for cvar")
    if risk == "cpw" and not eta > 0:
        raise ValueError(f"agent.risk_eta={eta} must be > 0 for cpw")


def quantile_weights(num_quantiles: int, risk: str = "neutral", eta: float = 0.0) -> torch.Tensor:
    """Weights ``[N]`` (summing to 1) of fixed QR quantiles that give ``E Z(beta(tau))``."""
    edges = torch.linspace(0.0, 1.0, num_quantiles + 1, dtype=torch.float64)
    if risk == "neutral":
        return torch.full((num_quantiles,), 1.0 / num_quantiles)
    grid = torch.linspace(0.0, 1.0, 200_001, dtype=torch.float64)
    beta = torch.cummax(distort(grid, risk, eta), 0).values  # monotone, for the inversion
    # beta^-1(u): the smallest tau with beta(tau) >= u (1 where u is beyond beta's range, e.g. cvar).
    idx = torch.searchsorted(beta.contiguous(), edges).clamp(max=len(grid) - 1)
    inverse = torch.where(edges > beta[-1], torch.ones_like(edges), grid[idx])
    weights = (inverse[1:] - inverse[:-1]).clamp_min(0)
    return (weights / weights.sum()).float()
