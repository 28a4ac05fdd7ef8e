"""The evaluation protocol of the paper's section 4.

Every ``eval.interval_frames`` frames, ``eval.episodes`` episodes with the deterministic policy
(CEM without epsilon or noise), stepped together: one batched env of ``episodes`` copies, the CEM
run once per step for all of them, each copy stopping at its own end of episode.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.envs import EnvBase, SerialEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from qtopt_torchrl.envs import make_env, quiet_stdout


@dataclass
class EvalResult:
    """Returns of one evaluation: mean and std over episodes, and mean reward per step."""

    return_mean: float
    return_std: float
    reward_per_step: float
    episode_length: float
    returns: list[float]


def make_eval_env(env_id: str, episodes: int, seed: int, max_episode_steps: int | None) -> EnvBase:
    """``episodes`` copies of the env in one batched TorchRL env, seeded apart from training."""
    env = SerialEnv(episodes, lambda: make_env(env_id, max_episode_steps=max_episode_steps))
    with quiet_stdout():  # the copies are created here, in-process
        env.set_seed(seed)
    return env


@torch.no_grad()
def evaluate(env: EnvBase, policy, max_steps: int) -> EvalResult:
    """One evaluation: every copy of the batched ``env`` plays one episode with ``policy``."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(
            max_steps, policy, break_when_any_done=False, break_when_all_done=True, auto_cast_to_device=True
        )
    last = rollout[:, -1]  # finished copies hold their last step (partial steps)
    returns = last["next", "episode_reward"].reshape(-1).float()
    lengths = last["next", "step_count"].reshape(-1).float()
    return EvalResult(
        return_mean=returns.mean().item(),
        return_std=returns.std(unbiased=False).item(),
        reward_per_step=(returns.sum() / lengths.sum()).item(),
        episode_length=lengths.mean().item(),
        returns=returns.tolist(),
    )
