import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from qtopt_torchrl.fast import Backend
from qtopt_torchrl.modules import CEMConfig, MLPCritic
from qtopt_torchrl.objectives import PolyakLagUpdate, QTOptLoss


def _noisy(sigma=0.5):
    return MLPCritic(3, 2, [16], noisy_sigma=sigma)


def test_noise_on_in_exploration_mode_off_in_deterministic_mode():
    critic = _noisy()
    obs, act = torch.randn(5, 3), torch.rand(5, 2)
    with set_exploration_type(ExplorationType.RANDOM):
        y0 = critic(obs, act)
        critic.head.reset_noise()
        y1 = critic(obs, act)
    assert not torch.allclose(y0, y1)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        m0 = critic(obs, act)
        critic.head.reset_noise()
        m1 = critic(obs, act)
    assert torch.equal(m0, m1)
    mean_only = critic.head.weight_mu @ critic.torso(critic.state_layer(obs) + critic.action_layer(act)).T
    assert torch.allclose(m0.squeeze(-1), mean_only.squeeze(0) + critic.head.bias_mu, atol=1e-6)
    # The CEM's scorer follows the same switch (acting explores, evaluation does not).
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        score = Backend.choose("fp32", "cpu").scorer(critic, obs)(act.unsqueeze(1))
    assert torch.allclose(score.squeeze(1), m0.squeeze(-1), atol=1e-5)


def _batch(n=8):
    return TensorDict(
        {
            "observation": torch.randn(n, 3),
            "action": torch.rand(n, 2),
            "next": {"observation": torch.randn(n, 3), "reward": torch.randn(n, 1), "terminated": torch.zeros(n, 1, dtype=torch.bool)},
        },
        [n],
    )


def test_loss_trains_through_the_noise_and_sigma_gets_gradients():
    critic = _noisy()
    loss = QTOptLoss(critic, -torch.ones(2), torch.ones(2), cem=CEMConfig(16, 4, 2))
    PolyakLagUpdate(loss, tau=0.1, lag=10)
    out = loss(_batch())  # LossModule forward would run DETERMINISTIC; QTOptLoss samples RANDOM
    out["loss_value"].backward()
    assert critic.head.weight_sigma.grad is not None and critic.head.weight_sigma.grad.abs().sum() > 0
    assert critic.head.bias_sigma.grad.abs().sum() > 0


def test_reset_noise_resamples_online_target_and_lagged_noise():
    critic = _noisy()
    loss = QTOptLoss(critic, -torch.ones(2), torch.ones(2))
    PolyakLagUpdate(loss, tau=0.1, lag=10)
    sets = [loss.value_network_params, loss.target_value_network_params, loss.lagged_value_network_params]
    before = [p["head", "weight_epsilon"].clone() for p in sets]
    loss.reset_noise()
    after = [p["head", "weight_epsilon"] for p in sets]
    assert all(not torch.equal(b, a) for b, a in zip(before, after))
    assert torch.equal(after[0], critic.head.weight_epsilon)  # the acting critic sees the new noise
    assert not torch.equal(after[1], after[2])  # each parameter set draws its own noise


def test_factorised_initialisation_of_fortunato_et_al():
    """mu ~ U[-1/sqrt(p), 1/sqrt(p)] and sigma = sigma_0 / sqrt(p) for weights and bias (p = input width):
    TorchRL's own layer gives the one-output head's bias sigma_0, sqrt(p) times too much."""
    from qtopt_torchrl.modules import QRCritic

    for head in (MLPCritic(3, 2, [64], noisy_sigma=0.05).head, QRCritic(3, 2, [64], 10, noisy_sigma=0.05).head):
        p = head.in_features
        assert torch.allclose(head.weight_sigma, torch.full_like(head.weight_sigma, 0.05 / p**0.5))
        assert torch.allclose(head.bias_sigma, torch.full_like(head.bias_sigma, 0.05 / p**0.5))
        bound = 1 / p**0.5
        assert head.weight_mu.abs().max() <= bound and head.bias_mu.abs().max() <= bound
        assert head.weight_mu.std() > 0.5 * bound / 3**0.5  # uniform over the range, not zeros
