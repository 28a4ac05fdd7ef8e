"""Prioritized replay: TorchRL's sum-tree buffer as the paper uses it, and priority routing."""
import numpy as np
import pytest
import torch
from scipy.stats import chisquare
from tensordict import TensorDict

from qtopt_torchrl.bellman import BellmanUpdater
from qtopt_torchrl.data import PERConfig, make_data_buffer, make_training_buffer, route_priorities, set_beta

N = 20


def _filled(per=PERConfig(alpha=0.5, beta_start=0.4), n=N, batch=1000):
    buffer = make_data_buffer(100, batch_size=batch, per=per)
    buffer.extend(TensorDict({"x": torch.arange(n)}, [n]))
    return buffer


def test_sampling_frequencies_match_p_alpha():
    torch.manual_seed(0)
    priorities = torch.rand(N) * 5 + 0.1
    buffer = _filled()
    buffer.update_priority(torch.arange(N), priorities)
    counts = np.zeros(N)
    for _ in range(100):
        counts += np.bincount(buffer.sample()["index"].numpy(), minlength=N)
    probs = (priorities.double() ** 0.5).numpy()
    expected = probs / probs.sum() * counts.sum()
    assert chisquare(counts, expected).pvalue > 1e-3
    # A uniform distribution is rejected by the same test: it has power here.
    assert chisquare(counts, np.full(N, counts.sum() / N)).pvalue < 1e-6


def test_importance_weights_are_normalised_n_p_to_minus_beta():
    priorities = torch.linspace(0.5, 4.0, N)
    buffer = _filled(PERConfig(alpha=0.5, beta_start=0.4))
    buffer.update_priority(torch.arange(N), priorities)
    for beta in (0.4, 0.7, 1.0):
        buffer.sampler.beta = beta
        batch = buffer.sample()
        p = priorities**0.5 / (priorities**0.5).sum()
        w = (N * p) ** (-beta)
        expected = (w / w.max())[batch["index"]]
        assert torch.allclose(batch["priority_weight"], expected, rtol=1e-4)


def test_beta_is_annealed_linearly_over_training():
    buffer = _filled()
    per = PERConfig(beta_start=0.4, beta_end=1.0)
    for progress, beta in ((0.0, 0.4), (0.5, 0.7), (1.0, 1.0), (1.3, 1.0)):
        set_beta([buffer], per, progress)
        assert buffer.sampler.beta == pytest.approx(beta)


def test_updated_priorities_change_later_sampling_and_new_items_get_max_priority():
    buffer = _filled()
    before = (buffer.sample()["index"] == 3).float().mean()
    buffer.update_priority(torch.tensor([3]), torch.tensor([1000.0]))
    after = (buffer.sample()["index"] == 3).float().mean()
    assert before < 0.15 and after > 0.55  # sqrt(1000) / (sqrt(1000) + 19) = 0.62, +- 0.015 over 1000 draws
    buffer.extend(TensorDict({"x": torch.tensor([99])}, [1]))  # enters at the max priority
    share = (buffer.sample()["index"] == N).float().mean()
    assert 0.2 < share < 0.45  # two items of priority 1000 among 21: ~0.31 each


def _transitions(n, offset=0.0):
    return TensorDict(
        {
            "observation": torch.randn(n, 3) + offset,
            "action": torch.rand(n, 1) * 2 - 1,
            "next": {
                "observation": torch.randn(n, 3),
                "reward": torch.randn(n, 1),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
                "truncated": torch.zeros(n, 1, dtype=torch.bool),
                "done": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def test_routing_sends_each_priority_to_its_own_source_buffer():
    online, offline = _filled(n=10, batch=4), _filled(n=10, batch=4)
    training = make_training_buffer(6, batch_size=6)
    batch = TensorDict(
        {
            "data_source": torch.tensor([0, 1, 0, 1, 1, 0]),
            "data_index": torch.tensor([2, 2, 5, 7, 9, 8]),
            "td_error": torch.tensor([10.0, 20.0, 30.0, 40.0, 50.0, 60.0]),
            "index": torch.arange(6),
        },
        [6],
    )
    route_priorities(batch, [online, offline], training)
    # The sum tree stores (priority + eps) ** alpha at each leaf (TorchRL's PrioritizedSampler).
    leaf = lambda buf, i: buf.sampler._sum_tree[i] ** 2  # alpha = 0.5
    assert leaf(online, 2) == pytest.approx(10.0, rel=1e-4) and leaf(offline, 2) == pytest.approx(20.0, rel=1e-4)
    assert leaf(online, 5) == pytest.approx(30.0, rel=1e-4) and leaf(online, 8) == pytest.approx(60.0, rel=1e-4)
    assert leaf(offline, 7) == pytest.approx(40.0, rel=1e-4) and leaf(offline, 9) == pytest.approx(50.0, rel=1e-4)
    untouched = [i for i in range(10) if i not in (2, 5, 8)]
    assert all(leaf(online, i) == pytest.approx(1.0, rel=1e-4) for i in untouched)


@pytest.mark.parametrize("prioritize", ["data", "training", "both"])
def test_weights_come_from_the_prioritized_buffer(prioritize):
    from qtopt_torchrl.modules import MLPCritic
    from qtopt_torchrl.objectives import PolyakLagUpdate, QTOptLoss

    per = PERConfig()
    data = make_data_buffer(500, 16, per=per if prioritize in ("data", "both") else None)
    data.extend(_transitions(100))
    if prioritize in ("data", "both"):
        data.update_priority(torch.arange(100), torch.rand(100) * 10)
    training = make_training_buffer(16, 16, per=per if prioritize in ("training", "both") else None)
    loss = QTOptLoss(MLPCritic(3, 1, [8]), -torch.ones(1), torch.ones(1))
    PolyakLagUpdate(loss, tau=0.1, lag=5)
    pushed = BellmanUpdater(loss, data, training, 16).update()
    batch = training.sample()
    if prioritize == "data":
        # The data-buffer weights travelled through the Bellman updater with their transitions.
        order = torch.argsort(batch["data_index"])
        ref = torch.argsort(pushed["data_index"])
        assert torch.allclose(batch["priority_weight"][order], pushed["priority_weight"][ref])
        assert batch["priority_weight"].min() < 1.0
    else:
        # The training buffer's own (fresh, equal) priorities give unit weights; data weights are dropped.
        assert torch.allclose(batch["priority_weight"], torch.ones(16))
    loss(batch)
    route_priorities(batch, [data], training)
