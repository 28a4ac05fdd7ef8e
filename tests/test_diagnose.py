"""The critic diagnostic: Monte-Carlo returns by hand, rank metrics by hand, exact PyBullet restores, the command."""
import json
import math
import subprocess
import sys
import tempfile

import numpy as np
import pytest

from qtopt_torchrl.diagnosis import (
    SimState,
    discounted_return,
    make_pybullet_env,
    ranking_metrics,
    rollout_horizon,
    rollout_returns,
    spearman,
)
from test_end_to_end import ROOT, _run

ENV = "ReacherBulletEnv-v0"


def test_discounted_return_and_horizon_by_hand():
    assert discounted_return([1.0, -2.0, 4.0], 0.5) == pytest.approx(1.0 - 1.0 + 1.0)
    assert discounted_return([3.0], 0.9) == 3.0
    assert rollout_horizon(0.9, 1e-3) == 66  # 0.9^65 = 1.05e-3 > 1e-3 >= 0.9^66
    assert 0.9**66 <= 1e-3 < 0.9**65
    assert rollout_horizon(0.98, 1e-3) == 342


def test_ranking_metrics_by_hand():
    good = ranking_metrics([3.0, 2.0, 1.0], [30.0, 20.0, 10.0])
    assert good == {"spearman": 1.0, "best_action_agreement": 1.0, "true_spread": 20.0,
                    "predicted_spread": 2.0, "regret": 0.0}
    bad = ranking_metrics([1.0, 2.0, 3.0], [30.0, 20.0, 10.0])
    assert bad["spearman"] == pytest.approx(-1.0) and bad["best_action_agreement"] == 0.0 and bad["regret"] == 20.0
    # ranks 1,2,3,4 against 2,1,4,3: 1 - 6 * sum(d^2) / (n (n^2 - 1)) = 1 - 6 * 4 / 60
    assert spearman([1, 2, 3, 4], [2, 1, 4, 3]) == pytest.approx(0.6)
    assert spearman([1, 1, 1], [1, 2, 3]) == 0.0


def _advanced(env, steps, seed):
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, 2))
    return env


def test_state_restores_exactly_into_another_copy():
    a, b = _advanced(make_pybullet_env(ENV), 20, 3), _advanced(make_pybullet_env(ENV), 5, 99)
    with tempfile.TemporaryDirectory() as directory:
        state = SimState(a, directory, 0)
        actions = np.random.default_rng(1).uniform(-1, 1, (30, 2))
        first = [a.step(x)[:2] for x in actions]
        state.restore(b)
        # (not observe(b) here: PyBullet refreshes link poses, which the observation reads, at the next step)
        again = [b.step(x)[:2] for x in actions]
        assert all(np.array_equal(o1, o2) and r1 == r2 for (o1, r1), (o2, r2) in zip(first, again))
        # The physics alone is not the state: Reacher's reward differences a potential kept in Python.
        b.unwrapped.potential = 0.0
        b.unwrapped._p.restoreState(fileName=state.path)
        assert b.step(actions[0])[1] != first[0][1]
    a.close(), b.close()


def test_rollout_returns_match_a_hand_rollout():
    gamma, horizon = 0.5, 5
    source = _advanced(make_pybullet_env(ENV), 12, 7)
    copies = [make_pybullet_env(ENV) for _ in range(3)]
    reference = make_pybullet_env(ENV)
    first = np.array([[1.0, -1.0], [0.0, 0.0], [-0.5, 0.3]])
    policy = lambda obs: np.tile([0.2, -0.4], (len(obs), 1))  # noqa: E731  (a fixed "greedy" policy)
    with tempfile.TemporaryDirectory() as directory:
        state = SimState(source, directory, 0)
        returns = rollout_returns(copies, state, first, policy, gamma, horizon)
        for i, action in enumerate(first):
            state.restore(reference)
            rewards = [reference.step(action.astype(np.float32))[1]] + [reference.step(np.array([0.2, -0.4]))[1] for _ in range(horizon - 1)]
            assert returns[i] == pytest.approx(sum(r * gamma**k for k, r in enumerate(rewards)), rel=1e-12)
    assert len(set(np.round(returns, 9))) == 3  # the first actions matter
    for env in (source, reference, *copies):
        env.close()


def test_diagnose_command_on_a_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    proc = _run(run_dir, "total_frames=600", "gamma=0.9")  # (the horizon below)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = tmp_path / "diag.json"
    cmd = [sys.executable, "-m", "qtopt_torchrl.diagnose", str(run_dir), "--states", "3", "--actions", "4",
           "--episodes", "2", "--tolerance", "0.5", "--per-state", "--json", str(out), "--threads", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout)
    assert result == json.loads(out.read_text())
    assert result["frames"] == 600 and result["states"] == 3 and result["actions_per_state"] == 4
    assert result["horizon"] == math.ceil(math.log(0.5) / math.log(0.9)) == 7
    assert [(s["episode"], s["step"]) for s in result["per_state"]] == [(0, 0), (0, 149), (1, 0)]
    bias = [s["q_greedy"] - s["return_greedy"] for s in result["per_state"]]
    assert result["greedy"]["bias_mean"] == pytest.approx(np.mean(bias))
    assert result["ranking"]["chance_agreement"] == 0.25
    assert all(-1 <= s["spearman"] <= 1 and s["true_spread"] > 0 for s in result["per_state"])

    bad = subprocess.run([sys.executable, "-m", "qtopt_torchrl.diagnose", str(tmp_path / "none")],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("error:") and len(bad.stderr.strip().splitlines()) == 1


def test_the_periodic_probe_writes_its_rows_and_leaves_training_unchanged(tmp_path):
    """``diagnose.interval_frames``: a row of ``diagnose.csv`` per interval (and ``diagnose/*`` scalars), a resumed
    run continues the rows, and the run's own numbers are those of the same run without the probe (the probe
    forks the generators it draws from)."""
    import csv

    from qtopt_torchrl.diagnosis import PROBE_COLUMNS

    def rows(path):
        with open(path) as f:
            return list(csv.DictReader(f))

    small = ("gamma=0.5", "checkpoint.interval_minutes=null", "eval.final_episodes=0")  # (a 7-step horizon)
    probe = ("diagnose.interval_frames=300", "diagnose.states=2", "diagnose.actions=3", "diagnose.episodes=1")
    plain, probed, resumed = tmp_path / "plain", tmp_path / "probed", tmp_path / "resumed"
    assert _run(plain, "total_frames=600", *small).returncode == 0
    proc = _run(probed, "total_frames=600", *small, *probe)
    assert proc.returncode == 0, proc.stderr[-2000:]
    found = rows(probed / "diagnose.csv")
    assert list(found[0]) == list(PROBE_COLUMNS) and [int(r["frames"]) for r in found] == [300, 600]
    assert all(-1 <= float(r["spearman_mean"]) <= 1 and float(r["chance_agreement"]) == 1 / 3 for r in found)
    assert "critic probe at frame 300: bias" in (probed / "run.log").read_text()
    same = ("frames", "updates", "return_mean", "return_std", "train_return")
    assert [[r[k] for k in same] for r in rows(probed / "eval.csv")] == [[r[k] for k in same] for r in rows(plain / "eval.csv")]
    # a run stopped at 450 frames and resumed to 600 probes at 300 and 600, once each
    assert _run(resumed, "total_frames=450", *small, *probe).returncode == 0
    assert _run(resumed, "total_frames=600", *small, *probe, "resume=true").returncode == 0
    assert [int(r["frames"]) for r in rows(resumed / "diagnose.csv")] == [300, 600]


def test_the_probe_on_an_env_it_cannot_restore_is_refused_in_one_line(tmp_path):
    proc = _run(tmp_path / "run", "env=pendulum", "diagnose.interval_frames=300")
    assert proc.returncode != 0
    assert "diagnose.interval_frames needs a PyBullet env" in proc.stderr and "Traceback" not in proc.stderr
