"""The Bellman targets as pure functions (``objectives/functional.py``) against hand values, and every path
that computes a target going through them."""
import torch
from tensordict import TensorDict

from qtopt_torchrl.bellman import BellmanUpdater
from qtopt_torchrl.data import make_data_buffer, make_training_buffer
from qtopt_torchrl.fast import Backend
from qtopt_torchrl.fast import kernel as fused
from qtopt_torchrl.fast import update as plain
from qtopt_torchrl.modules import CEMConfig, MLPCritic, QRCritic
from qtopt_torchrl.modules.critic import critic_module
from qtopt_torchrl.objectives import ClippedAdam, functional, qtopt, quantile


def test_clipped_double_q_target_by_hand():
    """``y = r + gamma (1 - terminated) min(q1, q2)``: the smaller of the two bootstraps, none where terminal."""
    reward = torch.tensor([1.0, 0.5, -1.0, 2.0])
    terminated = torch.tensor([0.0, 0.0, 1.0, 0.0])
    q1 = torch.tensor([3.0, -2.0, 10.0, 4.0])
    q2 = torch.tensor([5.0, -4.0, 10.0, 4.0])
    y = functional.clipped_double_q_target(reward, terminated, 0.5, q1, q2)
    # 1 + 0.5 * 3, 0.5 + 0.5 * -4, -1 (terminal), 2 + 0.5 * 4
    torch.testing.assert_close(y, torch.tensor([2.5, -1.5, -1.0, 4.0]), rtol=0, atol=0)


def test_lower_mean_target_keeps_the_whole_distribution_with_the_lower_mean():
    """Per sample the distribution of the lower mean, not an element-wise min: sample 0's z2 has the lower
    mean though its first quantile is above z1's; a tie keeps z1; a terminal sample is its reward."""
    reward = torch.tensor([1.0, 0.0, 3.0])
    terminated = torch.tensor([0.0, 0.0, 1.0])
    z1 = torch.tensor([[0.0, 4.0, 8.0], [1.0, 2.0, 3.0], [7.0, 8.0, 9.0]])  # means 4, 2, 8
    z2 = torch.tensor([[1.0, 2.0, 3.0], [0.0, 2.0, 4.0], [0.0, 0.0, 0.0]])  # means 2, 2 (tie), 0
    y = functional.lower_mean_target(reward, terminated, 0.5, z1, z2)
    expected = torch.tensor([[1.5, 2.0, 2.5], [0.5, 1.0, 1.5], [3.0, 3.0, 3.0]])
    torch.testing.assert_close(y, expected, rtol=0, atol=0)
    assert not torch.equal(y[0], 1.0 + 0.5 * torch.minimum(z1[0], z2[0]))  # (what an element-wise min gives)


def test_every_target_path_calls_the_functions(monkeypatch):
    """``QTOptLoss``, ``QuantileQTOptLoss`` and ``PlainUpdate`` compute their targets through the functions: a
    spy in their place sees each path's call."""
    calls = []

    def spy(name, real):
        def wrapped(*args):
            calls.append(name)
            return real(*args)
        return wrapped

    for module, name in ((qtopt, "clipped_double_q_target"), (plain, "clipped_double_q_target"), (quantile, "lower_mean_target")):
        monkeypatch.setattr(module, name, spy(f"{module.__name__.rsplit('.', 1)[-1]}.{name}", getattr(functional, name)))
    torch.manual_seed(0)
    low, high = -torch.ones(2), torch.ones(2)
    cem = CEMConfig(num_samples=16, num_elites=4, num_iterations=2)
    batch = TensorDict({"observation": torch.randn(8, 5), "action": torch.rand(8, 2),
                        "next": {"observation": torch.randn(8, 5), "reward": torch.randn(8, 1),
                                 "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
    qtopt.QTOptLoss(MLPCritic(5, 2, [16]), low, high, cem=cem).compute_target(batch)
    quantile.QuantileQTOptLoss(QRCritic(5, 2, [16], num_quantiles=4), low, high, cem=cem).compute_target(batch)
    assert calls == ["qtopt.clipped_double_q_target", "quantile.lower_mean_target"]

    if fused._library() is None:
        return  # (PlainUpdate needs the fused AMX kernel)
    loss = qtopt.QTOptLoss(critic_module(MLPCritic(5, 2, [16])), low, high, cem=CEMConfig(), precision="auto",
                           backend=Backend.choose("auto", "cpu"))
    updater = qtopt.PolyakLagUpdate(loss, tau=0.2, lag=2)
    optimizer = ClippedAdam(loss.parameters(), lr=1e-3, max_grad_norm=1.0, fused=True)
    data = make_data_buffer(64, 8)
    data.extend(torch.cat([batch] * 8))
    bellman = BellmanUpdater(loss, data, make_training_buffer(8, 8), 8)
    assert plain.PlainUpdate.applies(loss, optimizer, updater, bellman, 1)
    calls.clear()
    plain.PlainUpdate(loss, optimizer, updater, bellman)()
    assert calls == ["update.clipped_double_q_target"]
