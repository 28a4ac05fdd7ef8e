"""``fast.Backend.scorer``, where a run's backend gives a critic its CEM scorer: a critic class it has never seen gets
the fast paths where its score head allows (a linear head over a ReLU torso), the plain-PyTorch scorer otherwise,
and in every case the scores of its own module; the reference backend gives every critic its own scorer."""
import pytest
import torch
from torch import nn

from qtopt_torchrl.fast import REFERENCE, Backend, kernel
from qtopt_torchrl.modules import MLPCritic

OBS, ACT = 9, 2
FP32 = Backend.choose("fp32", "cpu")
AUTO = Backend.choose("auto", "cpu")
BF16 = AUTO if AUTO.dtype is torch.bfloat16 else None  # (None where the CPU has no native bf16)


class DoubledCritic(MLPCritic):
    """A new scalar critic, ``Q = 2 (w.h + b)``, that says so in its score head."""

    def forward(self, observation, action):
        return 2 * super().forward(observation, action)

    def score_head(self):
        return 2 * self.head.weight, 2 * self.head.bias


class ForwardOnlyCritic(nn.Module):
    """A critic with nothing but a forward over ``[B, obs]`` states and ``[B, S, A]`` candidates."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(OBS + ACT, 16), nn.Tanh(), nn.Linear(16, 1))

    def forward(self, observation, action):
        if action.dim() == observation.dim() + 1:
            observation = observation.unsqueeze(-2).expand(*action.shape[:-1], -1)
        return self.net(torch.cat([observation, action], -1))


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(16, OBS, generator=g), torch.rand(16, 8, ACT, generator=g) * 2 - 1


def _reference(critic, obs, actions):
    out = critic(obs, actions)
    return (out[0] if isinstance(out, tuple) else out).squeeze(-1)


@pytest.mark.parametrize("name", ["doubled", "tanh", "forward-only"])
def test_a_critic_the_factory_does_not_know_scores_as_its_module(name):
    torch.manual_seed(0)
    critic = {"doubled": lambda: DoubledCritic(OBS, ACT, [32, 32]),
              "tanh": lambda: MLPCritic(OBS, ACT, [32, 32], activation=nn.Tanh),
              "forward-only": ForwardOnlyCritic}[name]()
    obs, actions = _inputs()
    with torch.no_grad():
        want = _reference(critic, obs, actions)
        torch.testing.assert_close(FP32.scorer(critic, obs)(actions), want, rtol=1e-5, atol=1e-5)  # fp32
        torch.testing.assert_close(REFERENCE.scorer(critic, obs)(actions), want, rtol=1e-5, atol=1e-5)
        if BF16 is not None:
            got = BF16.scorer(critic, obs)(actions)
            assert (got - want).abs().max() < 0.02 * want.abs().max() + 0.02


@pytest.mark.skipif(kernel._library() is None, reason="the fused AMX kernel does not run here")
def test_a_new_linear_head_over_a_relu_torso_gets_the_kernel_and_another_torso_the_generic_scorer():
    obs, _ = _inputs()
    bf16 = Backend.choose("bf16", "cpu")
    assert bf16.scoring == "fused"
    assert isinstance(bf16.scorer(DoubledCritic(OBS, ACT, [32, 32]), obs), kernel.FusedScorer)
    tanh = MLPCritic(OBS, ACT, [32, 32], activation=nn.Tanh)
    assert not isinstance(bf16.scorer(tanh, obs), kernel.FusedScorer)
    assert not isinstance(REFERENCE.scorer(DoubledCritic(OBS, ACT, [32, 32]), obs), kernel.FusedScorer)
