"""Final evaluation statistics, the evaluate command, videos, and refusals of bad checkpoints."""
import json
import shutil
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from qtopt_torchrl.errors import ConfigError
import torch
from tensordict.nn import TensorDictModule

from qtopt_torchrl.envs import make_env
from qtopt_torchrl.evaluation import SerialEnv, dumps_statistics, evaluate_episodes, summarize

from test_end_to_end import ROOT, _run


class ConstantRewardEnv(gym.Env):
    """Reward = the action's first component at every step, 10 steps: return = 10 * action."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, **kwargs):  # TorchRL's GymEnv passes frameskip
        super().__init__()

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(2, np.float32), float(action[0]), self.t >= 10, False, {}


gym.register("ConstantRewardTest-v0", entry_point=ConstantRewardEnv, max_episode_steps=50, reward_threshold=5.0)


def test_summary_statistics():
    result = summarize([1.0, 2.0, 3.0, 10.0], [5, 5, 5, 5], threshold=2.5, frames=7, updates=3)
    assert result.mean == 4.0 and result.median == 2.5 and result.min == 1.0 and result.max == 10.0
    std = np.std([1, 2, 3, 10], ddof=1)
    assert result.std == pytest.approx(std) and result.stderr == pytest.approx(std / 2)
    assert result.solved_share == 0.5 and result.frames == 7 and result.updates == 3
    assert result.returns == [1.0, 2.0, 3.0, 10.0] and result.lengths == [5, 5, 5, 5]  # in the order played
    assert json.loads(dumps_statistics(result.to_dict())) == result.to_dict()
    assert summarize([1.0], [1], None).solved_share is None


def test_scripted_policy_known_returns():
    env = SerialEnv(3, lambda: make_env("ConstantRewardTest-v0"))
    policy = TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 1), 0.7), ["observation"], ["action"])
    returns, lengths = evaluate_episodes(env, policy, 50, episodes=7, seed=0)
    assert returns == pytest.approx([7.0] * 7) and lengths == [10] * 7
    result = summarize(returns, lengths, gym.spec("ConstantRewardTest-v0").reward_threshold)
    assert result.mean == pytest.approx(7.0) and result.solved_share == 1.0 and result.std == pytest.approx(0, abs=1e-6)


def test_vector_evaluation_ends_each_copy_at_its_own_termination():
    """The evaluation env is Gymnasium's SyncVectorEnv under one TorchRL wrapper. Copies that terminate
    early (an inverted pendulum falling) are reset and play on unrecorded while the others finish: each
    copy's return and length equal a plain Gymnasium env's under the same seed and policy, and the
    evaluation stops at the longest episode."""
    from qtopt_torchrl.envs import quiet_stdout
    from qtopt_torchrl.evaluation import make_eval_env

    env_id, copies, seed = "InvertedPendulumBulletEnv-v0", 4, 3
    weights = torch.tensor([0.3, -1.0, 2.0, 0.5, -0.7])  # a poor, deterministic policy: episodes differ

    def act(obs):
        return torch.tanh(obs @ weights).unsqueeze(-1)

    calls = []

    def counted(obs):
        calls.append(1)
        return act(obs)

    env = make_eval_env(env_id, copies, seed, max_episode_steps=200)
    policy = TensorDictModule(counted, ["observation"], ["action"])
    returns, lengths = evaluate_episodes(env, policy, 200, episodes=copies, seed=seed)
    env.close()
    expected = []
    for k in range(copies):
        with quiet_stdout():
            ref = gym.make(env_id, max_episode_steps=200)
            ref.reset(seed=seed + k)  # TorchRL's set_seed resets with the seed; its reset() draws the next one
            obs, _ = ref.reset()
        total, steps, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, _ = ref.step(act(torch.as_tensor(obs, dtype=torch.float32)).numpy())
            total, steps, done = total + reward, steps + 1, terminated or truncated
        ref.close()
        expected.append((total, steps))
    assert len(set(lengths)) > 1, "the premise: copies end at different steps"
    assert lengths == [n for _, n in expected]
    assert len(calls) == max(lengths) < 200  # it stops once every copy has finished, not at the cap
    assert returns == pytest.approx([r for r, _ in expected], abs=1e-4)


def _evaluate(*args):
    cmd = [sys.executable, "-m", "qtopt_torchrl.evaluate", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("eval") / "run"
    proc = _run(run_dir, "total_frames=120", "env.max_episode_steps=20", "data.warmup_frames=40",
                "eval.interval_frames=60", "checkpoint.interval_frames=60", "eval.final_episodes=4",
                "replay.capacity=1000", "batch_size=16")
    assert proc.returncode == 0, proc.stderr[-2000:]
    return run_dir


def test_checkpoint_reproduces_the_runs_final_evaluation(trained_run):
    final = json.loads((trained_run / "final_eval.json").read_text())
    assert final["episodes"] == 4 and final["frames"] == 120 and final["solved_threshold"] == 18.0
    proc = _evaluate(trained_run, "--episodes", 4)
    assert proc.returncode == 0, proc.stderr[-2000:]
    again = json.loads(proc.stdout)
    for key in ("mean", "std", "median", "min", "max", "episodes", "frames", "updates", "seed", "returns", "lengths"):
        assert again[key] == pytest.approx(final[key]), key
    assert len(final["returns"]) == 4 and np.mean(final["returns"]) == pytest.approx(final["mean"])
    explored = json.loads(_evaluate(trained_run / "checkpoint", "--episodes", 4, "--exploration").stdout)
    assert explored["exploration"] is True


def test_video_has_expected_frames_and_size(trained_run, tmp_path):
    import imageio_ffmpeg

    video = tmp_path / "agent.mp4"
    proc = _evaluate(trained_run, "--episodes", 1, "--video", video, "--video-episodes", 2, "--video-size", "64x48")
    assert proc.returncode == 0, proc.stderr[-2000:]
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    assert meta["size"] == (64, 48)
    assert sum(1 for _ in reader) == 2 * (20 + 1)  # each episode: the reset frame and one per step


def test_bad_checkpoints_are_refused_with_one_line(trained_run, tmp_path):
    proc = _evaluate(trained_run, "--env", "HalfCheetahBulletEnv-v0")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == (
        "error: the checkpoint was trained on 'ReacherBulletEnv-v0', not 'HalfCheetahBulletEnv-v0'"
    )
    old = tmp_path / "old" / "checkpoint"
    shutil.copytree(trained_run / "checkpoint", old)
    manifest = json.loads((old / "manifest.json").read_text())
    (old / "manifest.json").write_text(json.dumps({**manifest, "format_version": 0}))
    proc = _evaluate(old.parent)
    assert proc.returncode == 2 and "format version 0" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    before = tmp_path / "v1" / "checkpoint"  # what this library wrote before the manifest
    before.mkdir(parents=True)
    shutil.copy(trained_run / "checkpoint" / "state.pt", before / "state.pt")
    proc = _evaluate(before.parent)
    assert proc.returncode == 2 and "has no manifest.json" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    corrupt = tmp_path / "corrupt" / "checkpoint"
    shutil.copytree(trained_run / "checkpoint", corrupt)
    (corrupt / "state.pt").write_bytes(b"not a checkpoint")
    proc = _evaluate(corrupt)
    assert proc.returncode == 2 and "state.pt has 16 bytes, the manifest says" in proc.stderr
    proc = _evaluate(tmp_path / "nowhere")
    assert proc.returncode == 2 and "neither a run directory" in proc.stderr


@pytest.mark.parametrize("agent", ["q2r_opt", "q2f_opt"])
def test_noisy_quantile_checkpoints_evaluate_and_reproduce(tmp_path, agent):
    run_dir = tmp_path / agent
    extra = ["agent.num_quantiles=8"] if agent == "q2r_opt" else ["agent.num_taus=8", "agent.num_target_taus=8"]
    proc = _run(run_dir, "total_frames=80", "env.max_episode_steps=20", "data.warmup_frames=40",
                "eval.interval_frames=80", "eval.final_episodes=2", "replay.capacity=500", "batch_size=16",
                f"agent={agent}", "exploration=noisy", "agent.hidden_sizes=[16,16]", *extra)
    assert proc.returncode == 0, proc.stderr[-2000:]
    final = json.loads((run_dir / "final_eval.json").read_text())
    again = json.loads(_evaluate(run_dir, "--episodes", 2).stdout)
    assert again["mean"] == pytest.approx(final["mean"])  # noisy critics evaluate with their mean weights


def test_another_cem_acts_and_is_recorded(trained_run):
    """--cem rebuilds the actor with another CEM (a finer argmax of the same critic); the statistics say which."""
    from qtopt_torchrl.evaluate import load_agent, parse_cem

    _, trainer = load_agent(trained_run, parse_cem("128,8,3"))
    config = trainer.actor.config
    assert (config.num_samples, config.num_elites, config.num_iterations) == (128, 8, 3)
    cfg, default = load_agent(trained_run)
    assert default.actor.config.num_samples == cfg.cem.num_samples != 128  # the run's own
    proc = _evaluate(trained_run, "--episodes", 2, "--cem", "128,8,3")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout)["cem"] == {"num_samples": 128, "num_elites": 8, "num_iterations": 3}
    bad = _evaluate(trained_run, "--cem", "8,16,2")
    assert bad.returncode != 0 and "elites <= samples" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    _, narrow = load_agent(trained_run, parse_cem("64,6,2,0.3"))  # a fourth value: the initial std
    assert narrow.actor.config.init_std == 0.3 and default.actor.config.init_std == cfg.cem.init_std != 0.3
    for text in ("64,6,2,0", "64,6", "64,6,2,0.1,5"):
        with pytest.raises(ConfigError, match="INIT_STD"):
            parse_cem(text)
    proc = _evaluate(trained_run, "--episodes", 2, "--cem", "16,4,2", "--cem-output", "mean")  # the elites' mean
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout)["cem"] == {"num_samples": 16, "num_elites": 4, "num_iterations": 2, "output": "mean"}


def test_evaluate_takes_threads_and_refuses_a_bad_count(tmp_path, capsys):
    import pytest

    from qtopt_torchrl.evaluate import main

    with pytest.raises(SystemExit) as stop:
        main([str(tmp_path), "--threads", "0"])
    assert stop.value.code == 2 and "--threads=0 must be >= 1" in capsys.readouterr().err
