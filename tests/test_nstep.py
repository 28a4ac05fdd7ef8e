"""n-step returns (``stabilizers.n_step``) in every data mode: the targets of online, mixed and offline batches by
hand, a dataset saved by an n-step run and read back, and the datasets that cannot serve a run refused up front."""
import json

import pytest
import torch
from tensordict import TensorDict

from qtopt_torchrl.config import check_run
from qtopt_torchrl.data.datasets import load_dataset, save_dataset
from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.objectives.qtopt import QTOptLoss
from test_config import _compose

GAMMA, C = 0.5, 10.0  # every target's Q(s', a*) is C (the critic is replaced): y = R + discount (1 - terminated) C
# Pendulum (3-D observations, actions in [-2, 2]). An episode of rewards 1, 2, 3, 4 that terminates at its
# 4th step, then one of 10, 20, 30 that the data cuts: the 3-step transitions stored from them, by the step
# they start at (observation[0]), and their targets with gamma = 0.5:
#   t0: R = 1 + 0.5 * 2 + 0.25 * 3 = 2.75, s_3 not terminal: y = 2.75 + 0.125 * 10 = 4.0
#   t1: R = 2 + 0.5 * 3 + 0.25 * 4 = 4.5, the window reaches the termination: y = 4.5
#   t2: R = 3 + 0.5 * 4 = 5 (cut at the episode's end, m = 2): y = 5
#   t3: R = 4 (m = 1): y = 4
#   t4: R = 10 + 0.5 * 20 + 0.25 * 30 = 27.5, not terminal: y = 27.5 + 1.25 = 28.75 (t5, t6: windows still open)
REWARDS = [1.0, 2.0, 3.0, 4.0, 10.0, 20.0, 30.0]
TERMINATED = [False, False, False, True, False, False, False]
TARGETS = {0: 4.0, 1: 4.5, 2: 5.0, 3: 4.0, 4: 28.75}
DISCOUNTS = {0: 0.125, 1: 0.125, 2: 0.25, 3: 0.5, 4: 0.125}
TINY = ["env=pendulum", "recipe=paper", "stabilizers.n_step=3", f"gamma={GAMMA}", "collector.num_envs=1",
        "batch_size=4", "agent.hidden_sizes=[16]", "cem.num_samples=8", "cem.num_elites=2", "threads=1",
        "logging.tensorboard=false", "replay.capacity=100", "eval.episodes=1"]


def _trainer(run_dir, *overrides, monkeypatch):
    from qtopt_torchrl.trainer import Trainer

    trainer = Trainer(_compose(*TINY, *overrides), run_dir)
    monkeypatch.setattr(trainer.loss, "q", lambda network, observation, action: torch.full(
        observation.shape[:1], C, dtype=torch.float32))
    return trainer


def _steps(source: float):
    """The env steps above, one at a time as the loop takes them; observation = (t, source, 0)."""
    steps = []
    for t, (reward, terminated) in enumerate(zip(REWARDS, TERMINATED)):
        steps.append(TensorDict({
            "observation": torch.tensor([float(t), source, 0.0]),
            "action": torch.zeros(1),
            "next": {
                "observation": torch.tensor([t + 1.0, source, 0.0]),
                "reward": torch.tensor([reward]),
                "terminated": torch.tensor([terminated]),
                "truncated": torch.tensor([False]),
                "done": torch.tensor([terminated]),
                "episode_reward": torch.tensor([reward]),
            },
        }, []))
    return steps


def _collect(trainer, source: float):
    for step in _steps(source):
        trainer._ingest(step, 200)


def _check_targets(batch, sources):
    """Every target of the Bellman ``batch`` is the hand-computed one of its transition; it holds ``sources``."""
    observation = batch["observation"]
    targets = batch[QTOptLoss.default_keys().target_value].reshape(-1)
    assert {float(s) for s in observation[:, 1]} == set(sources)
    for row, target in zip(observation, targets):
        assert target.item() == pytest.approx(TARGETS[int(row[0])]), (row.tolist(), target.item())


def _close(trainer):
    trainer.eval_env.close()
    trainer.env.close()


@pytest.fixture
def n_step_dataset(tmp_path, monkeypatch):
    """A dataset saved by an online ``n_step=3`` run (``Trainer.save_dataset``) from the steps above (source 0)."""
    trainer = _trainer(tmp_path / "online", monkeypatch=monkeypatch)
    _collect(trainer, 0.0)
    path = trainer.save_dataset(tmp_path / "ds")
    stored = trainer.data.online.storage[: len(trainer.data.online)].exclude("index")  # (TorchRL's own key)
    _close(trainer)
    return path, stored


def test_online_n_step_targets_by_hand(tmp_path, monkeypatch):
    trainer = _trainer(tmp_path / "run", monkeypatch=monkeypatch)
    _collect(trainer, 1.0)
    assert len(trainer.data.online) == 5
    stored = trainer.data.online.storage[:5]
    assert [DISCOUNTS[int(t)] for t in stored["observation"][:, 0]] == stored["discount"].reshape(-1).tolist()
    torch.manual_seed(0)
    _check_targets(trainer.bellman.update(push=False), {1.0})
    _close(trainer)


def test_a_dataset_saved_by_an_n_step_run_keeps_its_discounts(n_step_dataset):
    path, stored = n_step_dataset
    manifest = json.loads((path / "manifest.json").read_text())
    assert (manifest["n_step"], manifest["gamma"]) == (3, GAMMA)
    assert manifest["action_box"] == {"low": [-2.0], "high": [2.0]}
    loaded, _ = load_dataset(path, env_id="Pendulum-v1", n_step=3, gamma=GAMMA)
    assert set(loaded.keys(True, True)) == set(stored.keys(True, True))
    for key in stored.keys(True, True):
        assert torch.equal(loaded[key], stored[key]), key


def test_offline_n_step_targets_by_hand(tmp_path, monkeypatch, n_step_dataset):
    trainer = _trainer(tmp_path / "run", "data=offline", f"data.offline_path={n_step_dataset[0]}",
                       monkeypatch=monkeypatch)
    torch.manual_seed(0)
    for _ in range(3):  # (a few batches: every transition of the five is drawn)
        _check_targets(trainer.bellman.update(push=False), {0.0})
    _close(trainer)


def test_mixed_n_step_targets_by_hand(tmp_path, monkeypatch, n_step_dataset):
    trainer = _trainer(tmp_path / "run", "data=mixed", f"data.offline_path={n_step_dataset[0]}",
                       monkeypatch=monkeypatch)
    _collect(trainer, 1.0)
    trainer.data.online_fraction = 0.5  # two online and two offline transitions a batch
    torch.manual_seed(0)
    _check_targets(trainer.bellman.update(push=False), {0.0, 1.0})
    _close(trainer)


def _one_step_dataset(path, config=None, **kwargs):
    steps = torch.stack(_steps(0.0))
    del steps["next", "episode_reward"]
    save_dataset(steps, path, env_id="Pendulum-v1", config=config, **kwargs)
    return path


@pytest.mark.parametrize("mode", ["offline", "mixed"])
def test_datasets_that_cannot_serve_a_run_are_refused_before_training(tmp_path, monkeypatch, n_step_dataset, mode):
    one_step = _one_step_dataset(tmp_path / "one_step", gamma=0.9)
    old = _one_step_dataset(tmp_path / "old", config={"stabilizers": {"n_step": 3}, "gamma": GAMMA})
    manifest = json.loads((old / "manifest.json").read_text())  # (as version 1 wrote it: no n_step, no gamma)
    manifest = {k: v for k, v in manifest.items() if k not in ("n_step", "gamma", "action_box")}
    (old / "manifest.json").write_text(json.dumps({**manifest, "format_version": 1}))
    cases = [
        ((one_step,), "holds 1-step transitions, the run has stabilizers.n_step=3: pass stabilizers.n_step=1"),
        ((n_step_dataset[0], "stabilizers.n_step=1"), "holds 3-step transitions, the run has stabilizers.n_step=1"),
        ((n_step_dataset[0], "gamma=0.9"), "holds 3-step returns summed with gamma=0.5, the run has gamma=0.9"),
        ((old,), "was saved by a stabilizers.n_step=3 run before datasets kept the discount"),
    ]
    for (path, *overrides), message in cases:
        cfg = _compose(*TINY, f"data={mode}", f"data.offline_path={path}", *overrides)
        with pytest.raises(ConfigError, match=f"^data.offline_path: dataset {path} {message}"):
            check_run(cfg, tmp_path / "never")  # (what run.py checks before it makes the run dir)
        with pytest.raises(ConfigError, match=message):
            _trainer(tmp_path / "never", f"data={mode}", f"data.offline_path={path}", *overrides,
                     monkeypatch=monkeypatch)
    # a one-step dataset serves every one-step run, whatever its gamma
    cfg = _compose(*TINY, f"data={mode}", f"data.offline_path={one_step}", "stabilizers.n_step=1")
    assert check_run(cfg, tmp_path / "fresh") == "fresh"
