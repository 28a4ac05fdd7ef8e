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
