"""Where a Reacher policy's episodes end: the fingertip's distance to the target over the episode and the size of
the actions once it is there, for a QT-Opt run (its checkpoint, optionally acting with another CEM) or a
``baseline_sac.py`` run, on deterministic episodes seeded as a final evaluation (``--seed``: another run's, so that two runs play the same
targets; the median distance is bimodal across targets, so compare runs on the same ones).

Reacher's return is mostly progress, 100 per metre the fingertip closes on the target, less an energy cost per
step that grows with |action x joint speed|: a policy that stops 3 cm short forgoes ~3, one that keeps pushing
while there pays the energy. ``docs/learning.md`` section 7d uses it to compare the tuned QT-Opt with SAC.

Usage: python benchmarks/reacher_endgame.py RUN_DIR [--cem SAMPLES,ELITES,ITERATIONS[,INIT_STD]] [--episodes 30]
       [--seed EPISODE_SEED] [--json OUT.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

STEPS = (0, 10, 20, 30, 50, 75, 100, 149)  # the steps whose distances are reported
LATE = 100  # actions from this step on count as "once it is there"


def sac_actor(run_dir: Path):
    """The deterministic actor of a ``baseline_sac.py`` run, its final checkpoint's weights loaded."""
    import baseline_sac as sac

    from qtopt_torchrl.checkpoint import find_checkpoint

    hp = json.loads((run_dir / "config.json").read_text())
    env = sac.make_env(hp["env_id"], seed=0, max_episode_steps=hp["episode_cap"])
    actor, qvalue = sac.make_sac(env, hp["hidden_sizes"])
    with torch.no_grad():
        actor(env.reset())
    loss = sac.SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", alpha_init=hp["alpha_init"],
                       target_entropy=hp["target_entropy"], action_spec=env.action_spec, delay_qvalue=True,
                       deactivate_vmap=True)
    loss.make_value_estimator(gamma=hp["gamma"])
    loss.load_state_dict(sac.load_checkpoint(find_checkpoint(run_dir), {})["loss"])
    env.close()
    return actor, hp["env_id"], int(hp["episode_cap"]), int(hp["seed"])


def qtopt_actor(run_dir: Path, cem: str | None):
    from qtopt_torchrl.evaluate import load_agent, parse_cem

    cfg, trainer = load_agent(run_dir, parse_cem(cem) if cem else None)
    return trainer.actor, cfg.env.id, trainer.episode_cap, int(cfg.seed)


def endgame(actor, env_id: str, cap: int, episode_seed: int, episodes: int) -> dict:
    """Median fingertip-target distance at ``STEPS`` and mean |action| from step ``LATE`` on, over ``episodes``
    deterministic episodes seeded ``episode_seed`` (as ``evaluate_episodes`` seeds them), in rounds of 10."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from qtopt_torchrl.evaluation import make_eval_env

    env = make_eval_env(env_id, 10, episode_seed, cap)
    env.set_seed(episode_seed)
    torch.manual_seed(episode_seed)
    distances, late_actions, returns = [], [], []
    for _ in range((episodes + 9) // 10):
        td, ret, dist, act = env.reset(), torch.zeros(10), [], []
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(cap):
                td = actor(td)
                act.append(td["action"].abs().mean(-1))
                td, following = env.step_and_maybe_reset(td)
                ret += td["next", "reward"].reshape(10)
                dist.append(torch.linalg.norm(td["next", "observation"][:, 2:4], dim=-1))  # fingertip - target
                td = following
        distances.append(torch.stack(dist)[list(STEPS)].T)
        late_actions.append(torch.stack(act[LATE:]).mean(0))
        returns.append(ret)
    env.close()
    d = torch.cat(distances)[:episodes].numpy()
    return {"episodes": episodes, "return_mean": float(torch.cat(returns)[:episodes].mean()),
            "median_distance_at": dict(zip(map(str, STEPS), np.median(d, 0).round(4).tolist())),
            "share_ending_within_1cm": float((d[:, -1] < 0.01).mean()),
            "late_mean_abs_action": float(torch.cat(late_actions)[:episodes].mean())}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--cem", default=None, help="QT-Opt runs: act with this CEM (evaluate's --cem)")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=None, help="episode seed (default: the run's final evaluation's)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    sac_run = (args.run_dir / "config.json").is_file()
    actor, env_id, cap, seed = sac_actor(args.run_dir) if sac_run else qtopt_actor(args.run_dir, args.cem)
    if env_id != "ReacherBulletEnv-v0":
        raise SystemExit(f"{args.run_dir} trained on {env_id}: this measures ReacherBulletEnv-v0 only")
    from qtopt_torchrl.trainer import final_eval_seed

    episode_seed = final_eval_seed(seed) if args.seed is None else args.seed
    result = {"run": str(args.run_dir), "cem": args.cem, "episode_seed": episode_seed,
              **endgame(actor, env_id, cap, episode_seed, args.episodes)}
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
