from pathlib import Path

import pytest
import torch

from qtopt_torchrl.envs import action_bounds, env_dims, make_env
from qtopt_torchrl.errors import ConfigError


def test_reacher_dims_bounds_and_seeding():
    env = make_env("ReacherBulletEnv-v0", seed=3)
    assert env_dims(env) == (9, 2)
    low, high = action_bounds(env.action_spec)
    assert torch.equal(low, -torch.ones(2)) and torch.equal(high, torch.ones(2))
    first = env.reset()["observation"]
    env.set_seed(3)
    assert torch.equal(env.reset()["observation"], first)
    rollout = env.rollout(200)  # the cap ends the episode at 150 steps, as truncation
    assert rollout.shape[0] == 150
    assert rollout["next", "truncated"][-1].item() and not rollout["next", "terminated"].any()
    assert torch.allclose(rollout["next", "episode_reward"][-1], rollout["next", "reward"].sum(0), atol=1e-4)


def test_gymnasium_ids_beyond_pybullet_work():
    env = make_env("Pendulum-v1", seed=0)
    assert env_dims(env) == (3, 1)
    low, high = action_bounds(env.action_spec)
    assert torch.equal(high, torch.full((1,), 2.0))


@pytest.mark.parametrize(
    "env_id, needle",
    [("NoSuchEnv-v0", "unknown env id 'NoSuchEnv-v0'"), ("CartPole-v1", "Discrete action space")],
)
@pytest.mark.parametrize("build", ["single", "vector", "serial", "eval"])
def test_bad_env_ids_give_one_line(env_id, needle, build):
    from qtopt_torchrl.envs import make_batched_env
    from qtopt_torchrl.evaluation import make_eval_env

    builders = {
        "single": lambda: make_env(env_id),
        "vector": lambda: make_batched_env(env_id, 2, 0, kind="vector"),  # the default collector's
        "serial": lambda: make_batched_env(env_id, 2, 0, kind="serial"),
        "eval": lambda: make_eval_env(env_id, 2, 0, None),
    }
    with pytest.raises(ConfigError) as err:
        builders[build]()
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_vector_env_transitions_equal_single_gymnasium_envs_across_the_autoreset():
    """``make_batched_env(kind="vector")``: every transition of every copy, including the truncating
    step (whose next observation must be the final one, not the reset one) and the steps after the
    reset, equals the one a plain Gymnasium env gives for the same actions, stepped the way the
    collector steps it."""
    import gymnasium as gym
    import numpy as np

    from qtopt_torchrl.envs import make_batched_env, quiet_stdout

    env = make_batched_env("ReacherBulletEnv-v0", 2, seed=5, max_episode_steps=20, kind="vector")
    actions = torch.rand(25, 2, 2) * 2 - 1
    td = env.reset()
    first, steps = td["observation"].clone(), []
    for t in range(25):
        td["action"] = actions[t]
        td, td_next = env.step_and_maybe_reset(td)  # what the collector does
        steps.append(td.clone())
        td = td_next
    env.close()
    with quiet_stdout():
        refs = [gym.make("ReacherBulletEnv-v0", max_episode_steps=20) for _ in range(2)]
        for k, ref in enumerate(refs):
            ref.reset(seed=5 + k)  # TorchRL's set_seed resets with the seed; its reset() draws the next one
    for k, ref in enumerate(refs):
        with quiet_stdout():
            obs, _ = ref.reset()
        assert np.allclose(obs, first[k].numpy(), atol=1e-6)
        for t in range(25):
            obs, reward, terminated, truncated, _ = ref.step(actions[t, k].numpy())
            assert np.allclose(obs, steps[t]["next", "observation"][k].numpy(), atol=1e-5), t
            assert reward == pytest.approx(steps[t]["next", "reward"][k].item(), abs=1e-5)
            assert truncated == steps[t]["next", "truncated"][k].item() == (t == 19), (t, truncated)
            if terminated or truncated:  # TorchRL resets the done copy (Gymnasium's autoreset is off)
                with quiet_stdout():
                    ref.reset()


def test_an_env_of_a_users_module_trains_by_its_module_id(tmp_path):
    # env.id=<module>:<Id>, as gym.make takes it: the module is imported before the config checks.
    import json
    import os
    import subprocess
    import sys

    from test_end_to_end import ROOT, TINY

    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(ROOT / "run.py"), f"hydra.run.dir={tmp_path / 'run'}", *TINY,
           "env.id=user_envs:PointToTarget-v0", "env.max_episode_steps=null", "total_frames=600",
           "logging.tensorboard=false"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd="/", env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    final = json.loads((tmp_path / "run" / "final_eval.json").read_text())
    assert final["frames"] == 600 and final["mean_episode_length"] <= 50
    missing = subprocess.run([*cmd[:2], f"hydra.run.dir={tmp_path / 'other'}", "env.id=no_such_module:Env-v0"],
                             capture_output=True, text=True, cwd="/", env=env, timeout=120)
    assert missing.returncode == 2 and "module 'no_such_module' cannot be imported" in missing.stderr
    assert not (tmp_path / "other").exists()
