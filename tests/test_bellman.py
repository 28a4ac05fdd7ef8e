import torch
from tensordict import TensorDict

from qtopt_torchrl.bellman import BellmanUpdater
from qtopt_torchrl.data import make_data_buffer, make_training_buffer
from qtopt_torchrl.modules import MLPCritic
from qtopt_torchrl.objectives import PolyakLagUpdate, QTOptLoss


def _transitions(n):
    return TensorDict(
        {
            "observation": torch.randn(n, 3),
            "action": torch.rand(n, 2) * 2 - 1,
            "next": {
                "observation": torch.randn(n, 3),
                "reward": torch.randn(n, 1),
                "terminated": torch.rand(n, 1) < 0.2,
                "truncated": torch.zeros(n, 1, dtype=torch.bool),
                "done": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def test_bellman_updater_writes_targets_of_the_sampled_transitions():
    critic = MLPCritic(3, 2, [16])
    loss = QTOptLoss(critic, -torch.ones(2), torch.ones(2), gamma=0.9)
    PolyakLagUpdate(loss, tau=0.5, lag=10)
    with torch.no_grad():  # make theta1 and theta2 differ so the clipped min matters
        loss.lagged_value_network_params["head", "bias"].add_(0.5)
    data = make_data_buffer(1000, batch_size=32)
    data.extend(_transitions(200))
    training = make_training_buffer(32, batch_size=32)
    bellman = BellmanUpdater(loss, data, training, batch_size=32)

    torch.manual_seed(1)
    pushed = bellman.update()
    assert len(training) == 32
    stored = training[:32]
    # The training buffer holds the sampled transitions, tagged with where they came from...
    source_rows = data[stored["data_index"]]
    assert torch.equal(stored["observation"], source_rows["observation"])
    assert (stored["data_source"] == 0).all()
    # ...and their targets: recomputing with the same CEM noise gives the same numbers.
    torch.manual_seed(1)
    batch = bellman.sample()
    expected = loss.compute_target(batch)
    assert torch.allclose(pushed["target_value"], expected)
    assert torch.allclose(stored["target_value"], expected)
    # Terminated transitions have target = reward exactly.
    term = stored["next", "terminated"].squeeze(-1)
    assert torch.allclose(stored["target_value"][term], stored["next", "reward"].squeeze(-1)[term])


def test_training_buffer_equal_to_batch_trains_each_transition_once():
    training = make_training_buffer(8, batch_size=8)
    training.extend(TensorDict({"x": torch.arange(8)}, [8]))
    assert sorted(training.sample()["x"].tolist()) == list(range(8))


def _updater(training_size, batch=32, per=None):
    loss = QTOptLoss(MLPCritic(3, 2, [16]), -torch.ones(2), torch.ones(2), gamma=0.9)
    PolyakLagUpdate(loss, tau=0.5, lag=10)
    data = make_data_buffer(1000, batch_size=batch)
    data.extend(_transitions(200))
    return BellmanUpdater(loss, data, make_training_buffer(training_size, batch, per=per), batch)


def test_a_one_batch_training_buffer_is_skipped_without_changing_the_gradient_step():
    from qtopt_torchrl.data import PERConfig

    assert _updater(32).holds_one_batch
    assert not _updater(64).holds_one_batch  # a larger buffer mixes older batches in
    assert not _updater(32, per=PERConfig()).holds_one_batch  # its sampling sets the weights

    bellman = _updater(32)
    latest = bellman.update(push=False)
    assert len(bellman.training_buffer) == 0
    # What the trainer would otherwise have trained on: the same batch, written and sampled back.
    bellman.training_buffer.extend(latest.clone())
    sampled = bellman.training_buffer.sample()
    assert not torch.equal(sampled["data_index"], latest["data_index"])  # reordered...
    assert torch.equal(sampled["data_index"].sort().values, latest["data_index"].sort().values)  # ...not changed

    grads = []
    for batch in (latest, sampled):
        bellman.loss.zero_grad(set_to_none=True)
        out = bellman.loss(batch)
        out["loss_value"].backward()
        grads.append((out["loss_value"].detach(), [p.grad.clone() for p in bellman.loss.parameters() if p.grad is not None]))
    (loss_a, grads_a), (loss_b, grads_b) = grads
    torch.testing.assert_close(loss_a, loss_b, rtol=1e-6, atol=1e-7)
    assert len(grads_a) == 5  # the online critic: state layer (weight, bias), action layer, head (weight, bias)
    for a, b in zip(grads_a, grads_b):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
