import pytest
import torch
from torch import nn

from qtopt_torchrl.modules import MLPCritic


def test_split_first_layer_equals_concat_mlp():
    critic = MLPCritic(5, 3, [32, 16])
    obs, act = torch.randn(7, 5), torch.randn(7, 3)
    w = torch.cat([critic.state_layer.weight, critic.action_layer.weight], dim=1)
    first = nn.functional.linear(torch.cat([obs, act], -1), w, critic.state_layer.bias)
    expected = critic.head(critic.torso(first))
    assert torch.allclose(critic(obs, act), expected, atol=1e-6)


def test_sample_dimension_is_broadcast_over_one_state_embedding():
    critic = MLPCritic(4, 2, [16, 16])
    obs, actions = torch.randn(6, 4), torch.randn(6, 10, 2)
    batched = critic(obs, actions)  # [6, 10, 1]
    looped = torch.stack([critic(obs, actions[:, j]) for j in range(10)], dim=1)
    assert batched.shape == (6, 10, 1)
    assert torch.allclose(batched, looped, atol=1e-6)


def test_make_critic_is_a_tensordict_module_the_loss_accepts():
    from omegaconf import OmegaConf
    from tensordict import TensorDict

    from qtopt_torchrl.modules import make_critic
    from qtopt_torchrl.objectives import QTOptLoss

    critic = make_critic(OmegaConf.create({"critic": "mlp", "hidden_sizes": [8]}), 3, 2)
    td = TensorDict({"observation": torch.randn(4, 3), "action": torch.randn(4, 2)}, [4])
    critic(td)
    assert td["state_action_value"].shape == (4, 1)
    loss = QTOptLoss(critic, -torch.ones(2), torch.ones(2))
    td["next"] = TensorDict(
        {"observation": torch.randn(4, 3), "reward": torch.zeros(4, 1), "terminated": torch.ones(4, 1, dtype=torch.bool)}, [4]
    )
    out = loss(td)
    # terminated with zero reward: target 0, so the loss is the Huber of the online Q itself.
    q = critic.module(td["observation"], td["action"]).squeeze(-1)
    assert torch.allclose(out["loss_value"], torch.nn.functional.huber_loss(q, torch.zeros(4)), atol=1e-6)


def test_the_late_action_critic_is_ddpgs_the_action_entering_the_second_layer():
    from qtopt_torchrl.modules import LateActionCritic

    critic = LateActionCritic(5, 3, [32, 16], action_layer=1)
    obs, act = torch.randn(7, 5), torch.randn(7, 3)
    trunk = critic.state_trunk[0]
    head = critic.action_head
    h = torch.relu(trunk(obs))  # the state alone through the first layer
    second = torch.relu(nn.functional.linear(torch.cat([h, act], -1),
                                             torch.cat([head.state_layer.weight, head.action_layer.weight], 1),
                                             head.state_layer.bias))
    torch.testing.assert_close(critic(obs, act), head.head(second))
    actions = torch.randn(7, 10, 3)  # CEM samples: one trunk pass a state, broadcast over them
    looped = torch.stack([critic(obs, actions[:, j]) for j in range(10)], dim=1)
    torch.testing.assert_close(critic(obs, actions), looped)
    torch.testing.assert_close(critic.scorer(obs)(actions), looped.squeeze(-1))
    with pytest.raises(ValueError, match="action_layer=2 must be between 1 and 1"):
        LateActionCritic(5, 3, [32, 16], action_layer=2)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_the_late_action_critic_is_scored_on_its_heads_fast_path(precision):
    from qtopt_torchrl.fast import Backend
    from qtopt_torchrl.fast.scorers import fast_scorer
    from qtopt_torchrl.modules import LateActionCritic

    torch.manual_seed(0)
    critic = LateActionCritic(8, 2, [64, 64])
    backend = Backend.choose(precision, "cpu")
    obs, actions = torch.randn(16, 8), torch.rand(16, 32, 2) * 2 - 1
    with torch.no_grad():
        # a fast path takes it (without one, the backend would fall back to the critic's own plain scorer)
        assert fast_scorer(critic, obs, backend) is not None
        expected = critic(obs, actions).squeeze(-1)
        scores = backend.scorer(critic, obs)(actions)
    spread = (expected.amax(-1) - expected.amin(-1)).mean()
    assert (scores - expected).abs().max() <= (1e-5 if precision == "fp32" else 0.02 * spread)


def test_a_late_action_candidate_costs_a_sixtieth_of_the_first_layer_critics():
    """What the late-action critic is for: the max over actions scores many candidates of one state. Counted by
    torch's flop counter over 1,000 candidates of 64 states, Reacher's sizes (9 observations, A = 2)."""
    from torch.utils.flop_counter import FlopCounterMode

    from qtopt_torchrl.modules import LateActionCritic

    obs, actions = torch.randn(64, 9), torch.rand(64, 1000, 2)
    flops = {}
    for name, critic in (("mlp", MLPCritic(9, 2, [256, 256])), ("late", LateActionCritic(9, 2, [256, 256]))):
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            critic.scorer(obs)(actions)
        flops[name] = counter.get_total_flops()
    # per candidate: 2 * (2 * 256 + 256 * 256 + 256) against 2 * (2 * 256 + 256), the state passes aside
    assert flops["mlp"] / flops["late"] > 50, flops
