"""The evaluation protocol of the paper's section 4.

Every ``eval.interval_frames`` frames, ``eval.episodes`` episodes with the deterministic policy
(CEM without epsilon or noise), stepped together: one batched env of ``episodes`` copies, the CEM
run once per step for all of them. Each copy's result is its first episode; the copies play until all
of them have finished one, and a copy that ends earlier is reset and plays on, unrecorded. (Stopping the
finished copies instead would need TorchRL's partial steps, which Gymnasium's vector env refuses: it will
not step a finished copy before its reset.)
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn
from torchrl.envs import EnvBase, SerialEnv  # noqa: F401  (SerialEnv: re-exported for tests)
from torchrl.envs.utils import ExplorationType, set_exploration_type

from qtopt_torchrl.envs import check_env_id, make_batched_env, quiet_stdout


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
        returns, lengths = play_first_episodes(env, policy, max_steps)
    return EvalResult(
        return_mean=returns.mean().item(),
        return_std=returns.std(unbiased=False).item(),
        reward_per_step=(returns.sum() / lengths.sum()).item(),
        episode_length=lengths.mean().item(),
        returns=returns.tolist(),
    )


@torch.no_grad()
def play_first_episodes(env: EnvBase, policy, max_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Step every copy of the batched ``env`` with ``policy`` until each has finished one episode (or for
    ``max_steps``); returns each copy's first-episode return and length (its last step's, if unfinished).
    Copies that finish early are reset by TorchRL and step on, unrecorded, so the vector env never sees
    a finished copy stepped."""
    device = next((p.device for p in policy.parameters()), None) if isinstance(policy, nn.Module) else None
    td = env.reset()
    copies = td.batch_size.numel()
    returns, lengths = torch.zeros(copies), torch.zeros(copies)
    playing = torch.ones(copies, dtype=torch.bool)
    for _ in range(max_steps):
        td = policy(td) if device is None else policy(td.to(device)).to(env.device)
        td, following = env.step_and_maybe_reset(td)
        step = td["next"]
        returns = torch.where(playing, step["episode_reward"].reshape(copies).float(), returns)
        lengths = torch.where(playing, step["step_count"].reshape(copies).float(), lengths)
        playing &= ~step["done"].reshape(copies, -1).any(-1)
        if not playing.any():
            break
        td = following
    return returns, lengths


def final_eval_seed(seed: int) -> int:
    """Seed of the final evaluation's episodes (apart from training's and the curve's)."""
    return seed + 20_000


def solved_threshold(env_id: str) -> float | None:
    """The env's registered ``reward_threshold`` ("solved"), if it defines one."""
    return check_env_id(env_id).reward_threshold


@dataclass
class FinalEval:
    """Statistics of a many-episode evaluation (``final_eval.json``), and its per-episode ``returns`` and
    ``lengths`` in the order played. With those, two runs of one seed are compared episode by episode: on a
    fixed-length env (Reacher) the same seed plays the same starts whatever the policy, so their differences
    are paired, without the starts' own spread (docs/learning.md, "The evaluation's episodes")."""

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
    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def dumps_statistics(stats: dict) -> str:
    """``final_eval.json``'s text: one key a line, a list (the per-episode values) on its own one line."""
    lines = [f"  {json.dumps(key)}: {json.dumps(value)}" for key, value in stats.items()]
    return "{\n" + ",\n".join(lines) + "\n}\n"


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
        returns=[float(x) for x in r],
        lengths=[int(n) for n in lengths],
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
                round_returns, round_lengths = play_first_episodes(env, policy, max_steps)
            returns += round_returns.tolist()
            lengths += [int(n) for n in round_lengths.tolist()]
    return returns[:episodes], lengths[:episodes]
