import pytest
import torch
from tensordict import TensorDict

from qtopt_torchrl.modules import CEMConfig, MLPCritic
from qtopt_torchrl.objectives import PolyakLagUpdate, QTOptLoss
from qtopt_torchrl.objectives.functional import huber_element


def _state_only_critic() -> MLPCritic:
    """An MLP critic that ignores the action (zero action weights): Q(s', a*) is known without CEM."""
    critic = MLPCritic(2, 1, [4])
    with torch.no_grad():
        critic.action_layer.weight.zero_()
    return critic


def _set_head(params, weight: float, bias: float):
    params["head", "weight"].data.fill_(weight)
    params["head", "bias"].data.fill_(bias)


def _batch(terminated, truncated):
    n = len(terminated)
    return TensorDict(
        {
            "observation": torch.ones(n, 2),
            "action": torch.zeros(n, 1),
            "next": {
                "observation": torch.ones(n, 2),
                "reward": torch.tensor([[1.0], [2.0], [-1.0]][:n]),
                "terminated": torch.tensor(terminated).reshape(n, 1),
                "truncated": torch.tensor(truncated).reshape(n, 1),
            },
        },
        [n],
    )


def test_target_is_clipped_min_and_truncation_bootstraps():
    critic = _state_only_critic()
    loss = QTOptLoss(critic, -torch.ones(1), torch.ones(1), gamma=0.5)
    # Q = head(relu(state_layer(s))): with the head's weight 0, Q is the head's bias.
    _set_head(loss.value_network_params, 0.0, 0.3)  # online: Q(s, a) = 0.3
    _set_head(loss.target_value_network_params, 0.0, 4.0)  # theta1: 4
    _set_head(loss.lagged_value_network_params, 0.0, 3.0)  # theta2: 3 -> min is 3
    batch = _batch(terminated=[False, True, False], truncated=[False, False, True])
    target = loss.compute_target(batch)
    # not done: 1 + 0.5 * 3; terminated: 2 (no bootstrap); truncated: -1 + 0.5 * 3 (bootstraps).
    assert torch.allclose(target, torch.tensor([2.5, 2.0, 0.5]))
    # With theta1 the smaller one, the min picks it.
    _set_head(loss.target_value_network_params, 0.0, -2.0)
    assert torch.allclose(loss.compute_target(batch), torch.tensor([0.0, 2.0, -2.0]))


@pytest.mark.parametrize("name", ["huber", "mse"])
def test_loss_value_by_hand_with_weights_and_priorities(name):
    critic = _state_only_critic()
    loss = QTOptLoss(critic, -torch.ones(1), torch.ones(1), gamma=0.5, loss_function=name)
    _set_head(loss.value_network_params, 0.0, 0.3)
    _set_head(loss.target_value_network_params, 0.0, 4.0)
    _set_head(loss.lagged_value_network_params, 0.0, 3.0)
    batch = _batch(terminated=[False, True, False], truncated=[False, False, True])
    delta = 0.3 - torch.tensor([2.5, 2.0, 0.5])  # [-2.2, -1.7, -0.2]
    if name == "huber":  # |d| > 1: |d| - 0.5; else 0.5 d^2
        element = torch.tensor([1.7, 1.2, 0.02])
    else:
        element = 0.5 * delta**2
    out = loss(batch)
    assert torch.allclose(out["loss_value"], element.mean(), atol=1e-6)
    assert torch.allclose(batch["td_error"].squeeze(-1), element, atol=1e-6)
    weights = torch.tensor([0.5, 1.0, 2.0])
    batch = _batch(terminated=[False, True, False], truncated=[False, False, True])
    batch["priority_weight"] = weights
    assert torch.allclose(loss(batch)["loss_value"], (element * weights).mean(), atol=1e-6)


def test_precomputed_target_is_used_and_gradient_reaches_online_critic_only():
    critic = MLPCritic(2, 1, [8])
    loss = QTOptLoss(critic, -torch.ones(1), torch.ones(1))
    batch = _batch(terminated=[False, False, False], truncated=[False, False, False])
    batch["target_value"] = torch.tensor([10.0, 10.0, 10.0])
    q = critic(batch["observation"], batch["action"]).squeeze(-1).detach()
    out = loss(batch)
    assert torch.allclose(out["loss_value"], huber_element(q - 10.0).mean(), atol=1e-5)
    out["loss_value"].backward()
    assert critic.head.weight.grad is not None
    assert all(not p.requires_grad for p in loss.target_value_network_params.values(True, True))
    assert all(not p.requires_grad for p in loss.lagged_value_network_params.values(True, True))


def test_target_uses_cem_argmax_of_theta1():
    # theta1 prefers a = +1 (Q = a), theta2 prefers a = -1 (Q = -a); a* comes from theta1 only,
    # so min(Q1(a*), Q2(a*)) = min(1, -1) = -1 (with gamma 1, reward 0).
    critic = MLPCritic(1, 1, [1])
    loss = QTOptLoss(critic, -torch.ones(1), torch.ones(1), gamma=1.0, cem=CEMConfig(num_samples=256))
    for params, sign in ((loss.target_value_network_params, 1.0), (loss.lagged_value_network_params, -1.0)):
        params["state_layer", "weight"].data.zero_()
        params["state_layer", "bias"].data.fill_(5.0)  # keeps the ReLU in its linear part
        params["action_layer", "weight"].data.fill_(sign)
        params["head", "weight"].data.fill_(1.0)
        params["head", "bias"].data.fill_(-5.0)
    batch = TensorDict(
        {"next": {"observation": torch.zeros(4, 1), "reward": torch.zeros(4, 1), "terminated": torch.zeros(4, 1, dtype=torch.bool)}},
        [4],
    )
    assert torch.allclose(loss.compute_target(batch), torch.full((4,), -1.0), atol=0.02)


def test_polyak_and_lag_semantics():
    critic = MLPCritic(2, 1, [4])
    loss = QTOptLoss(critic, -torch.ones(1), torch.ones(1))
    updater = PolyakLagUpdate(loss, tau=0.25, lag=3)
    online = loss.value_network_params["head", "bias"]
    theta1 = loss.target_value_network_params["head", "bias"]
    theta2 = loss.lagged_value_network_params["head", "bias"]
    start = online.detach().clone()
    with torch.no_grad():
        online.fill_(start.item() + 4.0)  # theta moves by +4
    updater.step()
    assert torch.allclose(theta1, start + 1.0)  # theta1 += 0.25 * (theta - theta1)
    assert torch.allclose(theta2, start)  # theta2 waits for the lag
    updater.step()
    assert torch.allclose(theta1, start + 1.75)
    assert torch.allclose(theta2, start)
    updater.step()  # third step: theta2 <- theta1
    expected = start + 1.75 + 0.25 * (4.0 - 1.75)
    assert torch.allclose(theta1, expected)
    assert torch.allclose(theta2, expected)
    assert updater.state_dict()["counter"] == 3


def test_polyak_keeps_stepping_the_live_parameters_after_a_state_load():
    """The updater gathers its tensors once; loading a checkpoint into the loss must not orphan them."""
    loss = QTOptLoss(MLPCritic(2, 1, [4]), -torch.ones(1), torch.ones(1))
    updater = PolyakLagUpdate(loss, tau=0.5, lag=100)
    updater.step()
    loss.load_state_dict(QTOptLoss(MLPCritic(2, 1, [4]), -torch.ones(1), torch.ones(1)).state_dict())
    theta = loss.value_network_params.detach().clone()
    theta1 = loss.target_value_network_params.detach().clone()
    updater.step()
    for key, value in loss.target_value_network_params.items(True, True):
        assert torch.allclose(value, (theta1.get(key) + theta.get(key)) / 2), key


@pytest.mark.parametrize("noisy_sigma", [None, 0.5])
def test_params_in_puts_each_parameter_set_in_the_network_as_to_module_does(noisy_sigma):
    """``params_in`` (the loss's swap of theta / theta1 / theta2 into its network, a tenth of
    ``to_module``'s cost) gives what ``to_module`` gives, noise buffers included, and puts back what was
    there: the network's own placeholders."""
    from qtopt_torchrl.modules.critic import network_of

    torch.manual_seed(0)
    loss = QTOptLoss(MLPCritic(3, 2, [8, 8], noisy_sigma=noisy_sigma), -torch.ones(2), torch.ones(2))
    network = network_of(loss.value_network)
    bias = ("head", "bias" if noisy_sigma is None else "bias_mu")
    with torch.no_grad():
        loss.target_value_network_params[bias].add_(1.0)
        loss.lagged_value_network_params[bias].add_(2.0)
    before = {name: t for name, t in network.named_parameters()}
    obs, act = torch.randn(5, 3), torch.rand(5, 2)
    values = []
    for params in (loss.value_network_params, loss.target_value_network_params, loss.lagged_value_network_params):
        with params.to_module(loss.value_network):
            expected = network(obs, act)
        for _ in range(2):  # (the second time from the cached slots)
            with loss.params_in(params):
                got = network(obs, act)
            torch.testing.assert_close(got, expected, rtol=0, atol=0)
        values.append(got)
    assert not torch.equal(values[0], values[1]) and not torch.equal(values[1], values[2])
    assert all(t is before[name] for name, t in network.named_parameters())


def test_bad_loss_arguments():
    with pytest.raises(ValueError, match="loss.name"):
        QTOptLoss(MLPCritic(1, 1, [2]), -torch.ones(1), torch.ones(1), loss_function="l1")
    with pytest.raises(ValueError, match="target.lag"):
        PolyakLagUpdate(QTOptLoss(MLPCritic(1, 1, [2]), -torch.ones(1), torch.ones(1)), tau=0.1, lag=0)
