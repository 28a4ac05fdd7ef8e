"""Environments: TorchRL's ``GymWrapper`` over any Gymnasium id with Box observations and actions.

Importing ``pybullet_envs_gymnasium`` registers the paper's PyBullet tasks (ReacherBulletEnv-v0,
HalfCheetahBulletEnv-v0, ...). The transforms are the ones the loop needs: float32 observations,
the episode return (``episode_reward``) and a step counter that caps episodes.
"""
from __future__ import annotations

import copy
import functools
import warnings
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    GymWrapper,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)

# (Gymnasium's registry, torch-free: config.validate asks it before torch loads; _register_pybullet re-exported)
from qtopt_torchrl.env_ids import _register_pybullet, check_env_id, quiet_stdout  # noqa: F401
from qtopt_torchrl.errors import ConfigError

PAPER_ENVS = (
    "ReacherBulletEnv-v0",
    "HalfCheetahBulletEnv-v0",
    "AntBulletEnv-v0",
    "HopperBulletEnv-v0",
    "Walker2DBulletEnv-v0",
)


class Spaces(NamedTuple):
    """What the config checks need of an env: its dimensions and action box (``check_spaces``)."""

    observation_dim: int
    action_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]


def _missing_dependency(env_id: str, err: gym.error.DependencyNotInstalled) -> ConfigError:
    """The one line for an env whose extra is not installed: the Gymnasium extra its entry point lives in
    (``gymnasium.envs.box2d...`` -> ``gymnasium[box2d]``), else Gymnasium's own words."""
    entry = str(check_env_id(env_id).entry_point)
    parts = entry.split(":")[0].split(".")
    extra = parts[2] if len(parts) > 3 and parts[:2] == ["gymnasium", "envs"] else None
    how = f'pip install "gymnasium[{extra}]"' if extra else str(err).splitlines()[0]
    return ConfigError(f"env {env_id!r} needs a package that is not installed ({type(err).__name__}): {how} "
                       f"into this environment, or pick another env")


@functools.lru_cache(maxsize=None)
def check_spaces(env_id: str) -> Spaces:
    """One-line ``ConfigError`` unless ``env_id`` can be made (its dependencies installed) and has Box actions with
    finite bounds and a flat Box observation; checked once per id, before any env of it is built (single, batched or
    eval). Returns its ``Spaces``."""
    check_env_id(env_id)
    try:  # (stderr too: a refusal after this check is one line, without pybullet's build-time banner above it)
        with warnings.catch_warnings(), quiet_stdout(stderr=True):
            warnings.simplefilter("ignore")
            env = gym.make(env_id)
    except gym.error.DependencyNotInstalled as err:
        raise _missing_dependency(env_id, err) from None
    try:
        _check_spaces(env_id, env)
        obs, act = env.observation_space, env.action_space
        return Spaces(int(obs.shape[0]), int(np.prod(act.shape)), tuple(map(float, np.ravel(act.low))),
                      tuple(map(float, np.ravel(act.high))))
    finally:
        env.close()


def _check_spaces(env_id: str, env: gym.Env) -> None:
    obs, act = env.observation_space, env.action_space
    if not isinstance(act, gym.spaces.Box):
        raise ConfigError(
            f"env {env_id!r} has a {type(act).__name__} action space; QT-Opt needs a continuous "
            f"Box action space (CEM searches over it): pick an env with Box actions"
        )
    if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
        raise ConfigError(
            f"env {env_id!r} has observation space {obs}; the MLP critics need a flat Box "
            f"observation vector: flatten it with a Gymnasium wrapper or pick another env"
        )
    if not (np.all(np.isfinite(act.low)) and np.all(np.isfinite(act.high))):
        raise ConfigError(f"env {env_id!r} has an unbounded action space {act}; CEM needs finite bounds")


class EpisodeRecorder(gym.Wrapper):
    """Records what makes an env's current episode reproducible: its RNG state before the episode's reset,
    the reset's arguments and the actions since; ``restore`` replays them into a fresh env.

    A resumed run continues its episodes where the checkpoint left them (an env rebuilt on resume would
    start new ones, and repeat the run's first start states). Replaying at most one episode of actions costs
    env steps only, no policy; PyBullet's physics is deterministic, so the replayed state is the recorded one.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self._episode = {"rng": None, "reset": {}, "actions": []}

    def rng_state(self) -> dict:
        return copy.deepcopy(self.unwrapped.np_random.bit_generator.state)

    def set_rng_state(self, state: dict) -> None:
        self.unwrapped.np_random.bit_generator.state = copy.deepcopy(state)

    def reset(self, **kwargs):
        self._episode = {"rng": self.rng_state(), "reset": copy.deepcopy(kwargs), "actions": []}
        return self.env.reset(**kwargs)

    def step(self, action):
        self._episode["actions"].append(np.array(action, copy=True))
        return self.env.step(action)

    def episode_state(self) -> dict:
        """The current episode, as ``restore`` takes it (plain Python and NumPy: ``torch.save``-able)."""
        return {**self._episode, "actions": list(self._episode["actions"])}

    def restore(self, state: dict) -> None:
        """Replay ``state``'s episode: the RNG as before its reset, the reset, its actions."""
        with quiet_stdout():
            self.set_rng_state(state["rng"])
            self.reset(**state["reset"])
            for action in state["actions"]:
                self.step(action)


def episode_recorders(env: EnvBase) -> list[EpisodeRecorder] | None:
    """The ``EpisodeRecorder`` of each copy of an env built here (single or ``vector``); ``None`` for the
    ``serial`` and ``parallel`` kinds, whose copies are TorchRL envs (and processes) of their own."""
    gym_env = getattr(getattr(env, "base_env", env), "_env", None)
    copies = getattr(gym_env, "envs", [gym_env])
    return list(copies) if all(isinstance(c, EpisodeRecorder) for c in copies) else None


def _make_gym(env_id: str, cap: int) -> EpisodeRecorder:
    with warnings.catch_warnings(), quiet_stdout():
        warnings.simplefilter("ignore")  # gymnasium's and pybullet's deprecation chatter
        return EpisodeRecorder(gym.make(env_id, max_episode_steps=cap))


def make_env(
    env_id: str,
    seed: int | None = None,
    max_episode_steps: int | None = None,
    device: str = "cpu",
) -> TransformedEnv:
    """A seeded TorchRL env for ``env_id`` with the transforms the loop needs.

    Args:
        env_id: a registered Gymnasium id (PyBullet ids are registered on import).
        seed: seed of the env's RNG (``None``: unseeded).
        max_episode_steps: episode cap; ``None`` keeps the id's own (150 Reacher, 1000 others).
        device: device of the env's tensors.
    """
    spec = check_env_id(env_id)
    check_spaces(env_id)
    cap = max_episode_steps or spec.max_episode_steps or 1000
    with warnings.catch_warnings(), quiet_stdout():
        warnings.simplefilter("ignore")
        base = GymWrapper(_make_gym(env_id, cap), device=device)
    env = TransformedEnv(
        base,
        Compose(DoubleToFloat(), StepCounter(max_steps=cap), RewardSum()),
    )
    if seed is not None:
        env.set_seed(seed)
    return env


BATCHED_KINDS = ("vector", "serial", "parallel")


def make_batched_env(
    env_id: str,
    num_envs: int,
    seed: int | None,
    max_episode_steps: int | None = None,
    kind: str = "serial",
) -> EnvBase:
    """``num_envs`` copies of the env stepped together as one batched TorchRL env.

    The policy then sees a ``[num_envs, obs]`` batch, so the CEM runs once per step for all of them.

    Args:
        kind: ``vector``: Gymnasium's ``SyncVectorEnv`` under one TorchRL ``GymWrapper`` (one tensordict
            per batched step; the fastest in one process, see ``benchmarks/bench_collect.py``);
            ``serial``: TorchRL's ``SerialEnv`` of ``make_env`` copies (a tensordict per env and step);
            ``parallel``: TorchRL's ``ParallelEnv`` (one worker process per env).
    """
    if num_envs < 1:
        raise ConfigError(f"num_envs={num_envs} must be >= 1")
    if kind not in BATCHED_KINDS:
        raise ConfigError(f"batched env kind {kind!r} is not one of {', '.join(BATCHED_KINDS)}")
    spec = check_env_id(env_id)
    check_spaces(env_id)
    if kind == "vector":
        cap = max_episode_steps or spec.max_episode_steps or 1000
        with warnings.catch_warnings(), quiet_stdout():
            warnings.simplefilter("ignore")
            vector = gym.vector.SyncVectorEnv(
                [functools.partial(_make_gym, env_id, cap)] * num_envs,
                autoreset_mode=gym.vector.AutoresetMode.DISABLED,  # TorchRL resets the done copies itself
            )
        env = TransformedEnv(GymWrapper(vector), Compose(DoubleToFloat(), StepCounter(max_steps=cap), RewardSum()))
    else:
        factory = functools.partial(make_env, env_id, max_episode_steps=max_episode_steps)
        env = (ParallelEnv if kind == "parallel" else SerialEnv)(num_envs, factory)
    if seed is not None:
        with quiet_stdout():  # serial and vector envs create their copies here, in-process
            env.set_seed(seed)
    return env


def env_dims(env) -> tuple[int, int]:
    """``(observation_dim, action_dim)`` of a TorchRL env built by ``make_env``."""
    return env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]


def action_bounds(action_spec) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low [A], high [A])`` of a bounded action spec, batched or not."""
    dim = action_spec.shape[-1]
    return action_spec.space.low.reshape(-1, dim)[0], action_spec.space.high.reshape(-1, dim)[0]
