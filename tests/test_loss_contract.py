"""What every critic loss promises, run over ``QTOptLoss`` and ``QuantileQTOptLoss`` (QR and IQN critics), in the
spirit of TorchRL's ``LossModuleTestBase``: keys remapped with ``set_keys`` survive a prioritized-replay round
trip (data buffer prioritized: sample, Bellman target, loss, priorities routed back), importance weights weight
the loss, the targets theta1 and theta2 get no gradient, and ``reset_noise``
resamples a noisy critic's noise in all three parameter sets.

The PER loop takes all its keys from the loss's ``tensor_keys``: the priority it routes back, the importance
weight, ``data_source`` and ``data_index`` (``data/buffers.py``, ``data/mixing.py``, ``bellman.py``), so remapping
any of them holds through a round trip over the data buffer, the training buffer or both.
"""
import pytest
import torch
from tensordict import TensorDict

from qtopt_torchrl.bellman import BellmanUpdater
from qtopt_torchrl.data import make_data_buffer, make_training_buffer
from qtopt_torchrl.data.buffers import PERConfig, combine_weights, is_prioritized, route_priorities
from qtopt_torchrl.modules import CEMConfig, IQNCritic, MLPCritic, QRCritic
from qtopt_torchrl.modules.critic import critic_module
from qtopt_torchrl.objectives import QTOptLoss, QuantileQTOptLoss

OBS, ACT, N = 5, 2, 32
CASES = {  # loss class, critic
    "qtopt": (QTOptLoss, lambda **kw: MLPCritic(OBS, ACT, [16], **kw)),
    "qr": (QuantileQTOptLoss, lambda **kw: QRCritic(OBS, ACT, [16], num_quantiles=8, **kw)),
    "iqn": (QuantileQTOptLoss, lambda **kw: IQNCritic(OBS, ACT, [16], num_cosines=8, num_scoring_taus=4, **kw)),
}
REMAPPED = dict(observation="obs", action="act", next_observation=("next", "obs"), reward=("next", "rew"),
                terminated=("next", "term"), value="q_value", target_value="bellman_target",
                data_source="came_from", data_index=("where", "row"))
PER_KEYS = dict(priority="priority", priority_weight="is_weight")  # (the PER loop's own two)


def _loss(case, noisy_sigma=None, **keys):
    torch.manual_seed(0)
    cls, critic = CASES[case]
    loss = cls(critic_module(critic(noisy_sigma=noisy_sigma)), -torch.ones(ACT), torch.ones(ACT),
               cem=CEMConfig(num_samples=16, num_elites=4, num_iterations=2))
    if keys:
        loss.set_keys(**keys)
    return loss


def _trained(loss):
    """theta's trained tensors (a distributional critic also holds buffers: its fixed fractions, cosines' indices)."""
    return [p for p in loss.value_network_params.values(True, True) if p.requires_grad]


def _transitions(loss, n=200, seed=0):
    """``n`` transitions under the loss's keys (its ``tensor_keys``)."""
    g, k = torch.Generator().manual_seed(seed), loss.tensor_keys
    data = TensorDict({}, [n])
    data.set(k.observation, torch.randn(n, OBS, generator=g))
    data.set(k.action, torch.rand(n, ACT, generator=g) * 2 - 1)
    data.set(k.next_observation, torch.randn(n, OBS, generator=g))
    data.set(k.reward, torch.randn(n, 1, generator=g))
    data.set(k.terminated, torch.rand(n, 1, generator=g) < 0.2)
    return data


def _per_round_trip(loss, prioritize="data"):
    """A Bellman batch from the data buffer, the loss on it (straight, or through a training buffer of 4 batches),
    its priorities routed back with the loss's keys; ``prioritize`` says which buffers are prioritized. Returns the
    batch, the loss's output, the data buffer, the training buffer and the PER settings."""
    per = PERConfig()
    data = make_data_buffer(200, N, per=per if prioritize in ("data", "both") else None)
    data.extend(_transitions(loss))
    if prioritize in ("data", "both"):  # uneven priorities, so that the importance weights are not all 1
        data.update_priority(torch.arange(200), torch.rand(200, generator=torch.Generator().manual_seed(4)) * 5 + 0.1)
    if prioritize == "data":
        bellman = BellmanUpdater(loss, data, make_training_buffer(N, N), N)
        batch = bellman.update(push=False)
    else:
        bellman = BellmanUpdater(loss, data, make_training_buffer(4 * N, N, per=per), N)
        for _ in range(4):
            bellman.update()
        training = bellman.training_buffer
        training.update_priority(torch.arange(4 * N), torch.rand(4 * N, generator=torch.Generator().manual_seed(5)) + 0.1)
        batch = combine_weights(training.sample(), loss.tensor_keys)
    out = loss(batch)
    out["loss_value"].backward()
    route_priorities(batch, bellman.data_buffers, bellman.training_buffer, loss.tensor_keys)
    return batch, out, data, bellman.training_buffer, per


def _check_round_trip(loss, batch, out, data, training, per):
    k = loss.tensor_keys
    assert batch.get(k.target_value).shape[0] == N and batch.get(k.value).shape == (N, 1)
    weight = batch.get(k.priority_weight, None)
    assert weight is not None, f"the loss's weight key {k.priority_weight!r} is not in the batch"
    assert weight.std() > 0.01
    priority = batch.get(k.priority).reshape(-1)
    # the loss is the importance-weighted mean of the per-sample losses it wrote as priorities
    torch.testing.assert_close(out["loss_value"].detach(), (priority * weight.reshape(-1)).mean())
    assert (batch.get(k.data_source) == 0).all()
    for buffer, index in ((data, batch.get(k.data_index)), (training, batch.get("index", None))):
        if not is_prioritized(buffer):
            continue
        index = index.reshape(-1)
        once = (index.unsqueeze(0) == index.unsqueeze(1)).sum(0) == 1  # (a transition drawn twice keeps one of its two)
        assert once.sum() > N // 4
        stored = torch.as_tensor([buffer.sampler._sum_tree[int(i)] for i in index[once]])  # (p + eps) ** alpha
        torch.testing.assert_close(stored, (priority[once] + per.eps).pow(per.alpha), rtol=1e-5, atol=1e-7)
    return batch


@pytest.mark.parametrize("case", CASES)
def test_remapped_keys_survive_a_per_round_trip(case):
    loss = _loss(case, **REMAPPED)
    assert loss.in_keys[:2] == ["obs", "act"]
    _check_round_trip(loss, *_per_round_trip(loss))


@pytest.mark.parametrize("prioritize", ["data", "training", "both"])
@pytest.mark.parametrize("key", [dict(priority="priority"), dict(priority_weight="is_weight"), PER_KEYS],
                         ids=["priority", "weight", "both_keys"])
def test_remapped_priority_keys_survive_a_per_round_trip(key, prioritize):
    loss = _loss("qtopt", **REMAPPED, **key)
    batch = _check_round_trip(loss, *_per_round_trip(loss, prioritize))
    defaults = {"priority": "td_error", "priority_weight": "priority_weight"}
    assert not any(defaults[name] in batch.keys() for name in key)  # (nothing left under the default names)


@pytest.mark.parametrize("case", CASES)
def test_every_loss_routes_remapped_priorities_through_both_buffers(case):
    loss = _loss(case, **REMAPPED, **PER_KEYS)
    _check_round_trip(loss, *_per_round_trip(loss, "both"))


@pytest.mark.parametrize("case", CASES)
def test_importance_weights_weight_the_loss_and_its_gradient(case):
    """Weights ``w`` give ``mean(w_i l_i)``; weight 0 removes a sample from the gradient, as its absence would."""
    loss = _loss(case)
    k = loss.tensor_keys
    batch = _transitions(loss, n=N)
    batch.set(k.target_value, loss.compute_target(batch))
    weight = torch.rand(N, 1, generator=torch.Generator().manual_seed(1))
    weight[N // 2:] = 0.0

    def run(td):
        loss.zero_grad(set_to_none=True)
        torch.manual_seed(2)  # (IQN's fractions)
        out = loss(td)
        out["loss_value"].backward()
        return out["loss_value"].detach(), td.get(k.priority).reshape(-1), [p.grad.clone() for p in _trained(loss)]

    weighted = batch.clone().set(k.priority_weight, weight)
    value, priority, grads = run(weighted)
    torch.testing.assert_close(value, (priority * weight.reshape(-1)).mean())
    # the first half alone, weighted the same, over the same denominator N
    half = batch[: N // 2].clone().set(k.priority_weight, weight[: N // 2])
    if case == "iqn":
        return  # (IQN draws its fractions per sample: half a batch draws others)
    half_value, _, half_grads = run(half)
    torch.testing.assert_close(value, half_value / 2)
    for g, h in zip(grads, half_grads):
        torch.testing.assert_close(g, h / 2, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("case", CASES)
def test_targets_are_frozen(case):
    """The loss computes its target (no ``target_value`` in the batch): the gradient reaches theta and neither
    theta1 nor theta2, which are not among the parameters an optimizer is given either."""
    loss = _loss(case)
    out = loss(_transitions(loss, n=N))
    out["loss_value"].backward()
    theta = _trained(loss)
    assert len(theta) >= 5 and all(p.grad is not None and p.grad.abs().sum() > 0 for p in theta)
    frozen = list(loss.target_value_network_params.values(True, True)) + list(loss.lagged_value_network_params.values(True, True))
    assert frozen and all(not p.requires_grad and p.grad is None for p in frozen)
    trained = {id(p) for p in loss.parameters()}
    assert not any(id(p) in trained for p in frozen) and all(id(p) in trained for p in theta)


@pytest.mark.parametrize("case", CASES)
def test_reset_noise_resamples_all_three_parameter_sets(case):
    """``reset_noise`` draws new noise in theta, theta1 and theta2 (the loss trains and bootstraps through the
    noisy weights); seeded, it draws the same; on a critic without noisy layers it does nothing."""
    def noise(loss):
        return [t.clone() for params in (loss.value_network_params, loss.target_value_network_params,
                                         loss.lagged_value_network_params)
                for key, t in params.items(True, True) if "epsilon" in str(key)]

    loss = _loss(case, noisy_sigma=0.5)
    before = noise(loss)
    assert len(before) >= 6  # (weight and bias noise of each set's noisy head)
    torch.manual_seed(3)
    loss.reset_noise()
    after = noise(loss)
    assert all(not torch.equal(a, b) for a, b in zip(before, after))
    torch.manual_seed(3)
    loss.reset_noise()
    assert all(torch.equal(a, b) for a, b in zip(after, noise(loss)))
    plain = _loss(case)
    values = [t.clone() for t in plain.parameters()]
    plain.reset_noise()
    assert not noise(plain) and all(torch.equal(a, b) for a, b in zip(values, plain.parameters()))
