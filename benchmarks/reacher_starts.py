"""How hard a seed's final evaluation is on Reacher, and how far each run stops short of what its episodes allow.

Reacher's reward is the progress of the potential ``-100 * |fingertip - target|`` plus two costs that are never
positive, so an episode's return is ``100 * (d0 - d_end) + costs <= 100 * d0``: its start's distance to the target
bounds it (its *ceiling*). The episodes of a final evaluation are fixed by the run's seed (seed + 20000, every
episode 150 steps, so the same starts whatever the policy), and so is their mean ceiling: a seed whose targets
start closer scores lower with the same skill. This prints, per seed, the mean ceiling of its final evaluation's
episodes and, for each run directory given, its final mean and its shortfall (ceiling - return), which compares
runs across seeds; where ``final_eval.json`` holds the per-episode returns, the shortfall's standard error is the
paired one (the starts' spread taken out).

Usage: .venv/bin/python benchmarks/reacher_starts.py [--seeds 133156 254306 369070] [--episodes 100] [RUN_DIR ...]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from qtopt_torchrl.evaluation import evaluate_episodes, final_eval_seed, make_eval_env  # noqa: E402

ENV_ID = "ReacherBulletEnv-v0"
EPISODE_STEPS = 150
EVAL_COPIES = 10  # eval.episodes: the final evaluation plays in rounds of the curve's batched env


class StartRecorder:
    """A deterministic policy (zero torque) that records each episode's first observation: every episode of a
    Reacher round starts together, at the round's first step."""

    def __init__(self, action_dim: int):
        self.action_dim, self.step, self.starts = action_dim, 0, []

    def __call__(self, td):
        if self.step % EPISODE_STEPS == 0:
            self.starts.append(td["observation"].clone())
        self.step += 1
        return td.set("action", torch.zeros(*td.batch_size, self.action_dim))


def start_distances(seed: int, episodes: int = 100) -> np.ndarray:
    """The fingertip-to-target distance at the start of each of the final evaluation's ``episodes`` episodes of
    a run with ``seed``, in the order ``final_eval.json`` lists them (the observation's entries 2-3 are the
    fingertip-minus-target vector)."""
    env = make_eval_env(ENV_ID, EVAL_COPIES, seed + 10_000, EPISODE_STEPS)
    recorder = StartRecorder(env.action_spec.shape[-1])
    evaluate_episodes(env, recorder, EPISODE_STEPS, episodes, final_eval_seed(seed))
    env.close()
    starts = torch.cat(recorder.starts)[:episodes]
    return starts[:, 2:4].norm(dim=-1).double().numpy()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="*", type=Path, help="run directories (config.yaml's seed, final_eval.json)")
    parser.add_argument("--seeds", type=int, nargs="*", default=[133156, 254306, 369070])
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    runs = {}
    for run in args.runs:
        final = json.loads((run / "final_eval.json").read_text())
        seed = final["seed"] - 20_000
        runs[run] = (seed, final)
    seeds = list(dict.fromkeys(args.seeds + [seed for seed, _ in runs.values()]))
    ceilings = {seed: 100 * start_distances(seed, args.episodes) for seed in seeds}
    for seed, c in ceilings.items():
        print(f"seed {seed}: ceiling {c.mean():.2f} +- {c.std(ddof=1) / math.sqrt(len(c)):.2f} "
              f"(mean 100 x start distance over {len(c)} episodes)")
    for run, (seed, final) in runs.items():
        c = ceilings[seed][: final["episodes"]]
        returns = final.get("returns") or []
        if len(returns) == len(c):
            gap = c - np.asarray(returns)
            paired = f"+- {gap.std(ddof=1) / math.sqrt(len(gap)):.2f} (paired)"
        else:
            paired = "(no per-episode returns: no paired standard error)"
        print(f"{run}: seed {seed}, final {final['mean']:.2f} +- {final['stderr']:.2f}, "
              f"shortfall {c.mean() - final['mean']:.2f} {paired}")


if __name__ == "__main__":
    main()
