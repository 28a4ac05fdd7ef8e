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
def test_bad_env_ids_give_one_line(env_id, needle):
    with pytest.raises(ConfigError) as err:
        make_env(env_id)
    assert needle in str(err.value) and "\n" not in str(err.value)
