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
