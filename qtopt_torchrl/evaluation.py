"""The evaluation protocol of the paper's section 4.

Every ``eval.interval_frames`` frames, ``eval.episodes`` episodes with the deterministic policy
(CEM without epsilon or noise), stepped together: one batched env of ``episodes`` copies, the CEM
run once per step for all of them. Each copy's result is its first episode: the rollout runs for the
episode cap, and a copy that ends earlier is reset and plays on, unrecorded. (Stopping the copies that
are done instead would need partial steps, which Gymnasium's vector env refuses: it will not step a
finished copy before its reset.)
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torchrl.envs import EnvBase, SerialEnv  # noqa: F401  (SerialEnv: re-exported for tests)
from torchrl.envs.utils import ExplorationType, set_exploration_type

from qtopt_torchrl.envs import make_batched_env, quiet_stdout


@dataclass
class EvalResult:
    """Returns of one evaluation: mean and std over episodes, and mean reward per step."""

    return_mean: float
    return_std: float
    reward_per_step: float
    episode_length: float
    returns: list[float]


def make_eval_env(env_id: str, episodes: int, seed: int, max_episode_steps: int | None) -> EnvBase:
    """``episodes`` copies of the env in one batched TorchRL env, seeded apart from training: a Gymnasium
    ``SyncVectorEnv`` under one TorchRL wrapper: 0.44 s per evaluation of 10 Reacher episodes, against
    1.0 s for TorchRL's ``SerialEnv`` (1.2 ms of wrapper per copy and step), which spent 150 s of the
    default run's 16 minutes on its ~150 evaluations."""
    return make_batched_env(env_id, episodes, seed, max_episode_steps, kind="vector")


@torch.no_grad()
def evaluate(env: EnvBase, policy, max_steps: int) -> EvalResult:
    """One evaluation: every copy of the batched ``env`` plays one episode with ``policy``."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(max_steps, policy, break_when_any_done=False, auto_cast_to_device=True)
    returns, lengths = first_episodes(rollout)
    return EvalResult(
        return_mean=returns.mean().item(),
        return_std=returns.std(unbiased=False).item(),
        reward_per_step=(returns.sum() / lengths.sum()).item(),
        episode_length=lengths.mean().item(),
        returns=returns.tolist(),
    )


def first_episodes(rollout) -> tuple[torch.Tensor, torch.Tensor]:
    """Return and length of each copy's first episode in a ``[copies, T]`` rollout (the last step for a
    copy that never ended)."""
    done = rollout["next", "done"].reshape(*rollout.shape[:2], -1).any(-1)  # [copies, T]
    end = torch.where(done.any(1), done.float().argmax(1), done.shape[1] - 1)  # first done step
    first = rollout[torch.arange(rollout.shape[0]), end]
    return first["next", "episode_reward"].reshape(-1).float(), first["next", "step_count"].reshape(-1).float()


@dataclass
class FinalEval:
    """Statistics of a many-episode evaluation (``final_eval.json``)."""

    episodes: int
    mean: float
    std: float
    stderr: float
    median: float
    min: float
    max: float
    solved_threshold: float | None
    solved_share: float | None
    mean_episode_length: float
    frames: int | None = None
    updates: int | None = None
    seed: int | None = None
    exploration: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


def summarize(returns, lengths, threshold: float | None, **extra) -> FinalEval:
    """Mean, std, standard error, median, range and solved share of per-episode ``returns``."""
    r = np.asarray(returns, dtype=float)
    n = len(r)
    std = float(r.std(ddof=1)) if n > 1 else 0.0
    return FinalEval(
        episodes=n,
        mean=float(r.mean()),
        std=std,
        stderr=std / math.sqrt(n),
        median=float(np.median(r)),
        min=float(r.min()),
        max=float(r.max()),
        solved_threshold=threshold,
        solved_share=None if threshold is None else float((r >= threshold).mean()),
        mean_episode_length=float(np.mean(lengths)),
        **extra,
    )


@torch.no_grad()
def evaluate_episodes(env: EnvBase, policy, max_steps: int, episodes: int, seed: int, explore: bool = False):
    """``episodes`` episodes with ``policy`` in rounds of the batched ``env``. The env and the CEM's
    sampling are seeded with ``seed`` (on a forked torch RNG, so training's stream is untouched):
    the same seed gives the same episodes, during a run or from its checkpoint later.
    Returns ``(returns, lengths)``."""
    with quiet_stdout():
        env.set_seed(seed)
    returns, lengths = [], []
    mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        while len(returns) < episodes:
            with set_exploration_type(mode):
                rollout = env.rollout(max_steps, policy, break_when_any_done=False, auto_cast_to_device=True)
            round_returns, round_lengths = first_episodes(rollout)
            returns += round_returns.tolist()
            lengths += [int(n) for n in round_lengths.tolist()]
    return returns[:episodes], lengths[:episodes]
