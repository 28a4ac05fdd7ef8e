"""A user's own env, as a module of theirs would define it: ``env.id=user_envs:PointToTarget-v0`` (Gymnasium's
``module:Id`` form, imported before the config checks, as ``gym.make`` does). Not one of the project's envs."""
import gymnasium as gym
import numpy as np


class PointToTarget(gym.Env):
    """A point on a line moves by its action toward a target; reward ``-|x - target|`` a step, 50 steps an episode,
    ending early (terminated) once it is within 0.05 of the target."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-2.0, 2.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-0.25, 0.25, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.target = self.np_random.uniform(-1, 1, 2)
        return self._obs(), {}

    def step(self, action):
        self.x = float(np.clip(self.x + float(action[0]), -2, 2))
        distance = abs(self.x - self.target)
        return self._obs(), -distance, distance < 0.05, False, {}

    def _obs(self):
        return np.array([self.x, self.target], dtype=np.float32)


gym.register("PointToTarget-v0", entry_point=PointToTarget, max_episode_steps=50)
