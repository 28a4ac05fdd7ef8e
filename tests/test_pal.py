import math

import pytest
import torch

from qtopt_torchrl.objectives.functional import huber_element, pal_element, pal_lambda, pal_loss


def test_pal_loss_by_hand_on_both_branches():
    delta = torch.tensor([0.5, -2.0, 3.0])
    alpha = 0.4
    elements = [0.5 * 0.25, 2.0 ** 1.4 / 1.4, 3.0 ** 1.4 / 1.4]
    lam = (1.0 + 2.0**alpha + 3.0**alpha) / 3
    assert pal_loss(delta, alpha=alpha).item() == pytest.approx(sum(elements) / 3 / lam, rel=1e-6)


def test_pal_with_kappa_and_continuity():
    kappa, alpha = 2.0, 0.5
    delta = torch.tensor([1.5, -3.0])
    expected = torch.tensor([kappa**alpha * 0.5 * 1.5**2, kappa * 3.0**1.5 / 1.5])
    assert torch.allclose(pal_element(delta, alpha, kappa), expected)
    assert pal_lambda(delta, alpha, kappa).item() == pytest.approx((2.0**0.5 + 3.0**0.5) / 2)
    # The gradient is continuous at |d| = kappa (kappa**(1 + alpha) from both sides); the value is
    # not (0.5 vs 1 / (1 + alpha) times kappa**(2 + alpha)), as in the official PAL: only gradients matter.
    edge = torch.tensor([kappa - 1e-6, kappa + 1e-6], dtype=torch.float64, requires_grad=True)
    pal_element(edge, alpha, kappa).sum().backward()
    assert edge.grad[0].item() == pytest.approx(kappa ** (1 + alpha), rel=1e-4)
    assert edge.grad[1].item() == pytest.approx(kappa ** (1 + alpha), rel=1e-4)


def test_pal_lambda_is_detached():
    delta = torch.tensor([0.3, 2.0, -4.0], requires_grad=True)
    pal_loss(delta).backward()
    lam = pal_lambda(delta).item()
    # d/dd of mean(element)/lambda with lambda constant: the element gradients over (N * lambda).
    expected = torch.tensor([0.3, 2.0**0.4, -(4.0**0.4)]) / (3 * lam)
    assert torch.allclose(delta.grad, expected, atol=1e-6)


def test_expected_pal_gradient_equals_lap_gradient_monte_carlo():
    """Fujimoto et al. 2020: PAL under uniform sampling has the expected gradient of LAP, i.e. the
    Huber loss under prioritized sampling with priorities max(|d|, kappa)**alpha (LAP applies no
    importance weights: its priorities and Huber's clipped gradient cancel the bias)."""
    torch.manual_seed(0)
    alpha, kappa = 0.4, 1.0
    n = 64
    target = torch.randn(n) * 3
    q = torch.zeros(n, requires_grad=True)  # one parameter per transition: gradient = dL/d(delta_i)

    pal_loss(q - target, alpha, kappa).backward()  # PAL over the whole set = its uniform expectation
    pal_grad = q.grad.clone()

    priority = (q.detach() - target).abs().clamp_min(kappa).pow(alpha)
    probs = priority / priority.sum()
    lap_grad = torch.zeros(n)
    batches, batch = 4000, 64
    for _ in range(batches):
        idx = torch.multinomial(probs, batch, replacement=True)
        q.grad = None
        huber_element(q[idx] - target[idx], kappa).mean().backward()
        lap_grad += q.grad
    lap_grad /= batches
    # Monte-Carlo error per coordinate ~ 1/sqrt(batches * batch * p_i) relative: a few percent.
    assert torch.allclose(lap_grad, pal_grad, rtol=0.1, atol=2e-3)
    assert torch.nn.functional.cosine_similarity(lap_grad, pal_grad, dim=0) > 0.999
    # ...and it is not the plain uniform Huber gradient (the prioritization matters).
    q.grad = None
    huber_element(q - target, kappa).mean().backward()
    assert not torch.allclose(q.grad, pal_grad, rtol=0.1)
