"""benchmarks/reacher_starts.py: the start distances are those of the final evaluation's episodes, in their order,
and bound each episode's return (Reacher's reward is the potential's progress plus costs that are never positive)."""
import sys

import numpy as np
import torch

from test_end_to_end import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
from reacher_starts import EPISODE_STEPS, ENV_ID, EVAL_COPIES, start_distances  # noqa: E402

from qtopt_torchrl.evaluation import evaluate_episodes, final_eval_seed, make_eval_env  # noqa: E402


def test_start_distances_pair_with_the_final_evaluations_returns():
    seed, episodes = 7, 20
    ceilings = 100 * start_distances(seed, episodes)
    env = make_eval_env(ENV_ID, EVAL_COPIES, seed + 10_000, EPISODE_STEPS)
    generator, step, ends = torch.Generator().manual_seed(0), [0], []

    def small_random_torques(td):  # the arm moves (progress of either sign), the costs stay small
        if step[0] % EPISODE_STEPS == EPISODE_STEPS - 1:
            ends.append(td["observation"][:, 2:4].norm(dim=-1).clone())  # the distance before the last step
        step[0] += 1
        return td.set("action", 0.3 * (2 * torch.rand(*td.batch_size, 2, generator=generator) - 1))

    returns, lengths = evaluate_episodes(env, small_random_torques, EPISODE_STEPS, episodes, final_eval_seed(seed))
    env.close()
    progress = ceilings - 100 * torch.cat(ends)[:episodes].double().numpy()
    assert lengths == [EPISODE_STEPS] * episodes and np.ptp(progress) > 10  # the episodes differ
    # return = progress + costs: each episode's costs (and its last step's progress) are small, never a gain
    costs = progress - np.asarray(returns)
    assert ((costs > 0) & (costs < 6)).all(), costs.round(2)
    assert (np.asarray(returns) <= ceilings).all()
