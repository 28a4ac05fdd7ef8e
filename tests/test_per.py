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
        set_beta([buffer], per.beta(progress))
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


def _trainer(tmp_path, *overrides):
    from hydra import compose, initialize_config_dir

    from qtopt_torchrl.trainer import Trainer
    from test_end_to_end import ROOT, TINY

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*TINY, "logging.tensorboard=false", "replay=per", *overrides])
    trainer = Trainer(cfg, tmp_path)
    n = 400
    obs = torch.randn(n, 9)
    trainer.data.extend(TensorDict({
        "observation": obs, "action": torch.rand(n, 2) * 2 - 1,
        "next": {"observation": obs + 0.1 * torch.randn(n, 9), "reward": torch.randn(n, 1) * 3,
                 "terminated": torch.zeros(n, 1, dtype=torch.bool), "truncated": torch.zeros(n, 1, dtype=torch.bool),
                 "done": torch.zeros(n, 1, dtype=torch.bool)},
    }, [n]))
    return trainer


def _gradient_round(trainer):
    """One Bellman update and one gradient step's priority round trip, as the trainer's loop does them."""
    from qtopt_torchrl.data import combine_weights

    trainer._bellman_update()
    batch = combine_weights(trainer.training_buffer.sample())
    trainer.loss(batch)
    route_priorities(batch, trainer.data.buffers, trainer.training_buffer)
    return batch


def test_prioritized_training_buffer_samples_by_the_priorities_written_back(tmp_path):
    """The training buffer keeps several Bellman batches; after refills, what it samples follows the
    priorities the loss wrote back (entries not trained on since their push hold the max priority)."""
    trainer = _trainer(tmp_path, "replay.prioritize=training")
    buffer, b = trainer.training_buffer, trainer.cfg.batch_size
    size = buffer.storage.max_size
    assert size == 4 * b  # replay.training_buffer_batches x batch_size
    # What each slot should hold: a new entry enters at the running max of the priorities written so far
    # (1 before any), FIFO; the loss's element losses go back to the slots the gradient batch came from.
    expected, running = {}, 1.0
    for k in range(7):  # more refills than the FIFO holds batches: the oldest are overwritten
        pushed_at = (k * b) % size
        expected.update({slot: running for slot in range(pushed_at, pushed_at + b)})
        batch = _gradient_round(trainer)
        td = batch["td_error"].reshape(-1)
        expected.update(zip(batch["index"].tolist(), td.tolist()))
        running = max(running, float(td.max()))
    assert len(buffer) == size and sorted(expected) == list(range(size))
    counts = np.zeros(size)
    for _ in range(300):
        counts += np.bincount(buffer.sample()["index"].numpy(), minlength=size)
    probs = (np.array([expected[i] for i in range(size)]) + 1e-6) ** 0.5  # P(i) ~ (p_i + eps)^alpha
    assert chisquare(counts, probs / probs.sum() * counts.sum()).pvalue > 1e-3
    assert chisquare(counts, np.full(size, counts.sum() / size)).pvalue < 1e-6  # not uniform: it has power


def test_both_applies_the_product_of_the_two_samplings_weights(tmp_path):
    from qtopt_torchrl.data import combine_weights
    from qtopt_torchrl.data.buffers import DATA_WEIGHT_KEY

    trainer = _trainer(tmp_path, "replay.prioritize=both")
    trainer.data.online.update_priority(torch.arange(400), torch.rand(400) * 10 + 0.01)
    for _ in range(3):
        _gradient_round(trainer)  # training-buffer priorities written back: its weights differ from 1
    raw = trainer.training_buffer.sample()
    training_weight, data_weight = raw["priority_weight"].clone(), raw[DATA_WEIGHT_KEY].clone()
    assert training_weight.min() < 0.99 and data_weight.min() < 0.99
    batch = combine_weights(raw)
    assert torch.allclose(batch["priority_weight"], training_weight * data_weight.reshape(training_weight.shape))
    # ... and the loss applies it: importance-weighted mean of the element losses
    out = trainer.loss(batch)
    q = trainer.loss.value_network(batch.clone())["state_action_value"].reshape(-1)
    from qtopt_torchrl.objectives.functional import huber_element

    element = huber_element(q - batch["target_value"].reshape(-1), 1.0)
    expected = (element * training_weight * data_weight.reshape(-1)).mean()
    assert torch.allclose(out["loss_value"], expected, rtol=1e-4)


def test_data_prioritized_weights_travel_and_uniform_has_none(tmp_path):
    trainer = _trainer(tmp_path, "replay.prioritize=data")
    trainer.data.online.update_priority(torch.arange(400), torch.rand(400) * 10 + 0.01)
    pushed = trainer.bellman.update(push=False)  # (one-batch uniform training buffer: trained as sampled)
    assert trainer.training_buffer.storage.max_size == trainer.cfg.batch_size  # the paper's, unchanged
    assert pushed["priority_weight"].min() < 1.0 and "data_priority_weight" not in pushed.keys()
    # the weights are the data buffer's (N P(i))^-beta / max, for the indices sampled
    tree = trainer.data.online.sampler._sum_tree
    p = torch.tensor([float(tree[i]) for i in range(400)])
    w = (400 * p / p.sum()) ** -0.4
    assert torch.allclose(pushed["priority_weight"].reshape(-1), (w / w.max())[pushed["data_index"]], rtol=1e-4)


def test_uniform_replay_carries_no_weights(tmp_path):
    from hydra import compose, initialize_config_dir

    from qtopt_torchrl.trainer import Trainer
    from test_end_to_end import ROOT, TINY

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*TINY, "logging.tensorboard=false"])
    trainer = Trainer(cfg, tmp_path)
    trainer.data.extend(_nine(100))
    batch = trainer.bellman.update(push=False)
    assert "priority_weight" not in batch.keys() and trainer.training_buffer.storage.max_size == 32


def _nine(n):
    obs = torch.randn(n, 9)
    return TensorDict({
        "observation": obs, "action": torch.rand(n, 2) * 2 - 1,
        "next": {"observation": obs, "reward": torch.randn(n, 1), "terminated": torch.zeros(n, 1, dtype=torch.bool),
                 "truncated": torch.zeros(n, 1, dtype=torch.bool), "done": torch.zeros(n, 1, dtype=torch.bool)},
    }, [n])


def _share_of_online_weight(online_priorities, offline_priorities, beta, draws=400):
    from qtopt_torchrl.data.mixing import MixedReplay

    per = PERConfig(alpha=0.5, beta_start=beta)
    buffers = []
    for priorities in (online_priorities, offline_priorities):
        buffer = make_data_buffer(len(priorities), 64, per=per)
        buffer.extend(TensorDict({"x": torch.arange(len(priorities))}, [len(priorities)]))
        buffer.update_priority(torch.arange(len(priorities)), priorities)
        buffers.append(buffer)
    mixed = MixedReplay(*buffers, online_fraction=0.5)
    online = total = 0.0
    for _ in range(draws):
        batch = mixed.sample(64)
        w = batch["priority_weight"].reshape(-1)
        online += float(w[batch["data_source"] == 0].sum())
        total += float(w.sum())
        assert "max_weight" not in batch.keys()
    return online / total


def test_mixed_per_weights_keep_the_scheduled_online_share():
    """Equal TD errors in both buffers plus one stale offline transition at priority 1e-3: the online
    share of the weight stays at the scheduled 0.5 (each buffer's own normalisation gave 0.775)."""
    equal = torch.ones(200)
    stale = torch.cat([torch.ones(199), torch.tensor([1e-3])])
    assert _share_of_online_weight(equal, stale, beta=0.4) == pytest.approx(0.5, abs=0.01)
    # With beta = 1 each half's weighted sum is unbiased for its buffer's uniform mean, whatever the
    # priorities: the online share of the weight is the online fraction in expectation.
    online, offline = torch.rand(200) * 5 + 0.1, torch.rand(300) ** 3 * 20 + 1e-3
    assert _share_of_online_weight(online, offline, beta=1.0, draws=1500) == pytest.approx(0.5, abs=0.02)


def test_the_training_loop_trains_on_the_product_of_both_samplings_weights(tmp_path):
    # Through the update the trainer calls (not a hand-written round): the weight the loss receives under
    # prioritize=both is the training buffer's times the data buffer's. (The test above calls combine_weights
    # itself, so a loop that skipped it would pass there.)
    from qtopt_torchrl.data.buffers import DATA_WEIGHT_KEY
    from qtopt_torchrl.update import GeneralUpdate

    trainer = _trainer(tmp_path, "replay.prioritize=both")
    assert isinstance(trainer.update, GeneralUpdate)
    trainer.data.online.update_priority(torch.arange(400), torch.rand(400) * 10 + 0.01)
    for _ in range(4):
        trainer.update()  # (training-buffer priorities written back: its weights differ from 1)
    sampled, received = {}, {}
    sample, forward = trainer.training_buffer.sample, trainer.loss.forward

    def spy_sample(*args, **kwargs):
        batch = sample(*args, **kwargs)
        sampled["training"], sampled["data"] = batch["priority_weight"].clone(), batch[DATA_WEIGHT_KEY].clone()
        return batch

    def spy_forward(batch):
        received["weight"] = batch["priority_weight"].clone()
        return forward(batch)

    trainer.training_buffer.sample = spy_sample
    trainer.loss.forward = spy_forward
    trainer.update()
    training, data = sampled["training"].reshape(-1), sampled["data"].reshape(-1)
    assert training.min() < 0.99 and data.min() < 0.99
    torch.testing.assert_close(received["weight"].reshape(-1), training * data)
