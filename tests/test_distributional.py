"""Q2R-Opt and Q2F-Opt: quantile losses, risk distortions, heads, and the distributional clipped double Q."""
import math

import pytest
import torch
from tensordict import TensorDict

from qtopt_torchrl.modules import CEMActor, CEMConfig
from qtopt_torchrl.fast import Backend
from qtopt_torchrl.modules.critic import IQNCritic, QRCritic, midpoint_taus
from qtopt_torchrl.modules.risk import distort, quantile_weights
from qtopt_torchrl.objectives import PolyakLagUpdate, QuantileQTOptLoss
from qtopt_torchrl.objectives.functional import quantile_huber_loss

FP32, BF16 = Backend.choose("fp32", "cpu"), Backend.choose("bf16", "cpu")


def _by_hand(pred, target, taus, kappa):
    out = []
    for b in range(pred.shape[0]):
        total = 0.0
        for i in range(pred.shape[1]):
            tau = float(taus[b, i] if taus.dim() == 2 else taus[i])
            acc = 0.0
            for j in range(target.shape[1]):
                u = float(target[b, j] - pred[b, i])
                huber = 0.5 * u * u if abs(u) <= kappa else kappa * (abs(u) - 0.5 * kappa)
                acc += abs(tau - (1.0 if u < 0 else 0.0)) * huber / kappa
            total += acc / target.shape[1]
        out.append(total)
    return torch.tensor(out)


@pytest.mark.parametrize("sampled", [False, True])
def test_quantile_huber_loss_against_its_formula(sampled):
    torch.manual_seed(0)
    pred, target = torch.randn(3, 4) * 2, torch.randn(3, 5) * 2
    taus = torch.rand(3, 4) if sampled else midpoint_taus(4)
    for kappa in (1.0, 0.5):
        assert torch.allclose(quantile_huber_loss(pred, target, taus, kappa), _by_hand(pred, target, taus, kappa), atol=1e-5)


def test_small_kappa_is_the_pinball_loss():
    torch.manual_seed(1)
    pred, target, taus = torch.randn(2, 6), torch.randn(2, 7), torch.rand(6)
    u = target.unsqueeze(1) - pred.unsqueeze(2)
    pinball = ((taus.view(1, -1, 1) - (u < 0).float()).abs() * u.abs()).mean(-1).sum(-1)
    assert torch.allclose(quantile_huber_loss(pred, target, taus, kappa=1e-5), pinball, atol=1e-4)


def test_shape_checks():
    with pytest.raises(ValueError, match="taus must be"):
        quantile_huber_loss(torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(4))


def test_qr_head_converges_to_the_true_quantiles():
    # Regress a QR critic (constant input) on samples of Exponential(1): its quantiles are -log(1 - tau).
    torch.manual_seed(0)
    critic = QRCritic(1, 1, [16, 16], num_quantiles=10)
    optim = torch.optim.Adam(critic.parameters(), lr=1e-2)
    obs, act = torch.zeros(256, 1), torch.zeros(256, 1)
    for _ in range(1500):
        z, taus = critic.quantiles(obs[:1], act[:1])
        samples = torch.distributions.Exponential(1.0).sample((1, 256))
        loss = quantile_huber_loss(z, samples, taus, kappa=0.01).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    truth = -torch.log(1 - midpoint_taus(10))
    z, _ = critic.quantiles(obs[:1], act[:1])
    assert torch.allclose(z.squeeze(0).detach(), truth, atol=0.15), (z, truth)


def test_distortions_closed_forms():
    tau = torch.linspace(0, 1, 11)
    assert torch.allclose(distort(tau, "neutral"), tau)
    assert torch.allclose(distort(tau, "cvar", 0.25), 0.25 * tau)
    assert torch.allclose(distort(tau, "wang", 0.0), tau, atol=1e-5)
    assert torch.allclose(distort(tau, "cpw", 1.0), tau, atol=1e-6)
    assert torch.allclose(distort(tau, "pow", 0.0), tau)
    # Where wrong formulas differ: Tversky-Kahneman's CPW at their eta = 0.71, and Pow both ways, by hand.
    for t in (0.1, 0.3, 0.5, 0.9):
        cpw = t**0.71 / (t**0.71 + (1 - t) ** 0.71) ** (1 / 0.71)
        assert distort(torch.tensor([t]), "cpw", 0.71).item() == pytest.approx(cpw, rel=1e-5)
        assert distort(torch.tensor([t]), "pow", 0.5).item() == pytest.approx(t ** (1 / 1.5), rel=1e-5)
        assert distort(torch.tensor([t]), "pow", -2.0).item() == pytest.approx(1 - (1 - t) ** (1 / 3), rel=1e-5)
    # CPW overweights the tails (inverse-S): above tau near 0, below it near 1 (at 0.5: 0.4606)
    assert distort(torch.tensor([0.05]), "cpw", 0.71).item() > 0.05
    assert distort(torch.tensor([0.5]), "cpw", 0.71).item() == pytest.approx(0.4606, abs=1e-3)
    # Pow: eta > 0 moves fractions up (seeking), eta < 0 down (averse)
    assert (distort(tau[1:-1], "pow", 0.5) > tau[1:-1]).all() and (distort(tau[1:-1], "pow", -0.5) < tau[1:-1]).all()
    normal = torch.distributions.Normal(0.0, 1.0)
    mid = torch.tensor([0.3])
    assert torch.allclose(distort(mid, "wang", -0.5), normal.cdf(normal.icdf(mid) - 0.5))
    assert (distort(tau[1:-1], "wang", -0.75) < tau[1:-1]).all()  # averse: fractions move down
    # QR weights: neutral is the mean; CVaR(0.5) averages the lower half of the quantiles.
    assert torch.allclose(quantile_weights(8), torch.full((8,), 1 / 8))
    assert torch.allclose(quantile_weights(8, "cvar", 0.5), torch.tensor([0.25] * 4 + [0.0] * 4), atol=1e-4)
    assert torch.allclose(quantile_weights(8, "wang", 0.0), torch.full((8,), 1 / 8), atol=1e-4)


@pytest.mark.parametrize(
    "make",
    [lambda: QRCritic(5, 2, [16, 16]), lambda: IQNCritic(5, 2, [16, 16], embedding_layer="first"),
     lambda: IQNCritic(5, 2, [16, 16]), lambda: IQNCritic(5, 2, [16, 16], noisy_sigma=0.5)],
    ids=["qr", "iqn-first", "iqn-last", "iqn-last-noisy"],
)
def test_head_shapes_with_the_cem_sample_dimension(make):
    critic = make()
    obs, actions = torch.randn(4, 5), torch.rand(4, 7, 2) * 2 - 1
    value, z, taus = critic(obs, actions)
    assert value.shape == (4, 7, 1) and z.shape[:2] == (4, 7) and taus.shape == z.shape
    scores = FP32.scorer(critic, obs)(actions)
    assert scores.shape == (4, 7) and torch.allclose(scores, value.squeeze(-1), atol=1e-5)
    # bf16 scoring stays close to fp32 (head in fp32).
    assert (BF16.scorer(critic, obs)(actions) - scores).abs().max() < 0.02
    z_single, taus_single = critic.quantiles(obs, actions[:, 0], num_taus=6)
    assert z_single.shape[0] == 4
    actor = CEMActor(critic, -torch.ones(2), torch.ones(2), CEMConfig(16, 4, 2))
    assert actor.act(obs).shape == (4, 2)


@pytest.mark.parametrize("layer", ["first", "last"])
def test_iqn_score_is_the_mean_of_its_quantiles_at_the_scoring_fractions(layer):
    """The folded scorer (embedding at the last layer) equals the explicit mean over the K fractions
    of the quantiles, themselves w.(h * phi(tau)) + b, under a risk distortion too."""
    torch.manual_seed(0)
    critic = IQNCritic(4, 2, [12, 10], num_scoring_taus=5, risk="cvar", risk_eta=0.4, embedding_layer=layer)
    obs, actions = torch.randn(3, 4), torch.rand(3, 6, 2) * 2 - 1
    hidden = critic.hidden(obs, actions)
    assert hidden.shape == (3, 6, 12 if layer == "first" else 10)
    taus = 0.4 * midpoint_taus(5)
    z = critic.quantiles_at(hidden, taus)
    if layer == "last":  # by hand: no hidden layer after the embedding
        phi = torch.relu(critic.cosine(torch.cos(torch.pi * taus[:, None] * torch.arange(64.0))))
        by_hand = (hidden.unsqueeze(-2) * phi * critic.head.weight[0]).sum(-1) + critic.head.bias
        assert torch.allclose(z, by_hand, atol=1e-5)
    assert torch.allclose(FP32.scorer(critic, obs)(actions), z.mean(-1), atol=1e-5)
    # Different fractions give different quantiles: the embedding is used.
    assert (critic.quantiles_at(hidden, torch.tensor([0.1, 0.9])).diff(dim=-1).abs() > 0).any()


def test_iqn_scoring_uses_distorted_midpoints():
    neutral, averse = IQNCritic(3, 1, [8, 8], num_scoring_taus=8), IQNCritic(3, 1, [8, 8], num_scoring_taus=4, risk="cvar", risk_eta=0.5)
    assert torch.allclose(neutral.scoring_taus, midpoint_taus(8))
    assert torch.allclose(averse.scoring_taus, 0.5 * midpoint_taus(4))


def _batch(n=6):
    return TensorDict(
        {
            "observation": torch.zeros(n, 2),
            "action": torch.zeros(n, 1),
            "next": {"observation": torch.zeros(n, 2), "reward": torch.ones(n, 1),
                     "terminated": torch.tensor([False, True] * (n // 2)).reshape(n, 1)},
        },
        [n],
    )


def test_clipped_double_q_takes_the_lower_mean_distribution():
    critic = QRCritic(2, 1, [4, 4], num_quantiles=5)
    loss = QuantileQTOptLoss(critic, -torch.ones(1), torch.ones(1), gamma=0.5)
    PolyakLagUpdate(loss, tau=0.1, lag=100)
    z1 = torch.tensor([-3.0, 0.0, 1.0, 2.0, 10.0])  # mean 2, smallest minimum
    z2 = torch.tensor([0.0, 0.5, 1.0, 1.5, 2.0])  # mean 1: the lower mean wins, whole
    for params, z in ((loss.target_value_network_params, z1), (loss.lagged_value_network_params, z2)):
        params["head", "weight"].data.zero_()  # the quantiles are the head's bias, whatever the input
        params["head", "bias"].data.copy_(z)
    target = loss.compute_target(_batch())
    expected = torch.stack([1 + 0.5 * z2, torch.ones(5)] * 3)
    assert torch.allclose(target, expected)
    # Swap: now theta1 has the lower mean and is kept.
    loss.target_value_network_params["head", "bias"].data.copy_(z2 - 5)
    assert torch.allclose(loss.compute_target(_batch())[0], 1 + 0.5 * (z2 - 5))


@pytest.mark.parametrize("cls", [QRCritic, IQNCritic])
def test_quantile_loss_trains_and_writes_priorities(cls):
    critic = cls(2, 1, [8, 8])
    loss = QuantileQTOptLoss(critic, -torch.ones(1), torch.ones(1), num_taus=6, num_target_taus=5, cem=CEMConfig(8, 2, 1))
    PolyakLagUpdate(loss, tau=0.1, lag=10)
    batch = _batch()
    out = loss(batch)
    out["loss_value"].backward()
    assert math.isfinite(out["loss_value"].item()) and batch["td_error"].shape == (6, 1)
    assert critic.head.weight.grad.abs().sum() > 0
    # Importance-weighted: the mean of each sample's quantile Huber loss times its weight, by hand
    # (QR's fractions are fixed, so the prediction is known; the target is the batch's own).
    if cls is QRCritic:
        batch = _batch()
        batch["target_value"] = torch.randn(6, 5)
        weight = torch.linspace(0.1, 1.0, 6)
        batch["priority_weight"] = weight
        with torch.no_grad():
            z, taus = critic.quantiles(batch["observation"], batch["action"])
        per_sample = _by_hand(z, batch["target_value"], taus, loss.kappa)
        assert loss(batch)["loss_value"].item() == pytest.approx(float((per_sample * weight).mean()), rel=1e-4)
        assert batch["td_error"].reshape(-1).tolist() == pytest.approx(per_sample.tolist(), rel=1e-4)
