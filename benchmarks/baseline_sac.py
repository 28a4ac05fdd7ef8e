"""SAC baseline in this project's harness: TorchRL's ``SACLoss``, the project's env factory and evaluation protocol.

The point is a side-by-side comparison on this machine: the same env (``qtopt_torchrl.envs.make_env``), the
same curve (every 2048 frames, 10 deterministic episodes on ``make_eval_env`` seeded ``seed + 10_000``), the
same ``eval.csv`` columns and the same 100-episode ``final_eval.json`` (seed ``seed + 20_000``) as the trainer.

Settings: rl-baselines3-zoo's ``hyperparams/sac.yml`` entry for ReacherBulletEnv-v0 (learning rate 7.3e-4 for
actor, critics and temperature; buffer 300k; batch 256; gamma 0.98; tau 0.02; train_freq 8 env steps then
gradient_steps 8; learning_starts 10k uniformly random actions; actor and twin critics MLP [400, 300], ReLU;
entropy coefficient learned from 1.0 towards target entropy -dim(A); one env). What differs: rl-zoo uses gSDE
(``use_sde: True``, ``log_std_init: -3``), which TorchRL does not implement; this uses SAC's ordinary
state-dependent Gaussian (TanhNormal) instead; the critic loss is the squared error (SB3's).

Speed (same algorithm and settings, fewer CPU cycles per update): ``SACLoss(deactivate_vmap=True)`` loops over the
two critics' parameter sets instead of vmapping them, Adam is ``fused=True`` (one kernel for all parameters instead
of a loop over tensors) and glibc keeps freed activations for reuse (``allocator.keep_freed_memory``). One update
is about 1 GFLOP of matrix products (actor and twin critics at [400, 300], batch 256), which bounds it at ~15 ms on
one thread of the 2-core host; see ``benchmarks/profile_sac.py``. The env is stepped by a loop of TorchRL's
``rand_action``/policy and ``step_and_maybe_reset``, as ``Collector`` does, so that the carried tensordict is
the run's own and a checkpoint can hold it.

Checkpoints: every ``--checkpoint-minutes`` (after a batch's updates and evaluation) and at the end, the
directory ``<out>/checkpoint`` (``qtopt_torchrl.checkpoint``: written to a temporary directory, then renamed; a
manifest of sizes and SHA-256s) holds the loss module's state (actor, twin critics, their targets, the temperature),
Adam's state, the replay buffer (TorchRL's ``dumps``: the storage as allocated, 38 MB at 300k rows), the torch /
NumPy / Python RNG states, the training env's episode so far (its RNG before the reset and the actions since,
replayed on resume) and the carried tensordict, the evaluation envs' RNGs, and the counters. ``--resume``
continues from it (a run with no checkpoint yet starts again from frame 0, so one command starts and resumes):
eval.csv rows written after the checkpoint are dropped and written again, and the resumed run's curve is the
uninterrupted run's, wall time apart (``tests/test_baseline_sac.py`` kills one mid-episode).

Usage: .venv/bin/python benchmarks/baseline_sac.py [--seed 133156] [--frames 300000] [--out runs/sac-reacher]
       [--threads 1] [--env ReacherBulletEnv-v0] [--resume] [--checkpoint-minutes 5] [--episode-cap N]
       [--eval-interval 2048]
The episode cap is the env id's own unless ``--episode-cap`` says otherwise (150 on Reacher, 1000 on the locomotion
envs, as the trainer's ``conf/env`` files keep them); rl-zoo gives these PyBullet envs the same SAC settings.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator  # noqa: E402
from torchrl.objectives import SACLoss, SoftUpdate  # noqa: E402

from qtopt_torchrl.allocator import keep_freed_memory  # noqa: E402
from qtopt_torchrl.checkpoint import find_checkpoint, load_checkpoint, rng_state, save_checkpoint, set_rng_state  # noqa: E402
from qtopt_torchrl.config import write_atomically  # noqa: E402
from qtopt_torchrl.envs import env_dims, episode_recorders, make_env  # noqa: E402
from qtopt_torchrl.evaluation import dumps_statistics, evaluate, evaluate_episodes, make_eval_env, summarize  # noqa: E402
from qtopt_torchrl.trainer import EVAL_COLUMNS, final_eval_seed, seed_everything, solved_threshold  # noqa: E402

RL_ZOO_REACHER = dict(
    lr=7.3e-4, buffer_size=300_000, batch_size=256, gamma=0.98, tau=0.02, train_freq=8, gradient_steps=8,
    learning_starts=10_000, hidden_sizes=[400, 300], alpha_init=1.0, target_entropy="auto",
)


def make_sac(env, hidden_sizes: list[int]):
    """The tanh-Gaussian actor and the Q network (``SACLoss`` makes the twin copies) for ``env``."""
    obs_dim, act_dim = env_dims(env)
    spec = env.action_spec
    actor_net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=hidden_sizes, activation_class=nn.ReLU),
        NormalParamExtractor(),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=False,
    )
    qvalue = ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=hidden_sizes, activation_class=nn.ReLU),
        in_keys=["observation", "action"],
    )
    return actor, qvalue


class EvalLog:
    """Appends the trainer's ``eval.csv`` rows (same columns) for one run directory.

    Args:
        keep_frames: on resume, the checkpoint's frame count: rows up to it stay, later ones go
            (``None``: a new file).
    """

    def __init__(self, out: Path, keep_frames: int | None = None):
        self.path = out / "eval.csv"
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=EVAL_COLUMNS)
        writer.writeheader()
        if keep_frames is not None and self.path.exists():
            with self.path.open() as f:  # (a row cut short by a kill has empty columns: it goes too)
                writer.writerows(r for r in csv.DictReader(f) if None not in r.values() and r["frames"].isdigit()
                                 and int(r["frames"]) <= keep_frames)
        write_atomically(self.path, text.getvalue())

    def write(self, row: dict) -> None:
        with self.path.open("a", newline="") as f:  # (only the trainer's columns, whichever they are)
            csv.DictWriter(f, fieldnames=EVAL_COLUMNS, extrasaction="ignore").writerow(row)


def sac_update(loss, optimizer, target, batch) -> None:
    """One gradient step of SAC: actor, twin critics and temperature (one Adam over their summed losses: their
    gradients touch disjoint parameters), then the critics' Polyak targets."""
    losses = loss(batch)
    total = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    target.step()


def run(seed: int, frames: int, out: Path, threads: int | None, env_id: str = "ReacherBulletEnv-v0",
        episode_cap: int = 150, eval_interval: int = 2048, eval_episodes: int = 10, final_episodes: int = 100,
        progress: bool = True, resume: bool = False, checkpoint_minutes: float = 5.0, **overrides) -> dict:
    """Train SAC for ``frames`` env frames into ``out``; returns the final evaluation's dict (or ``{}``).

    Args:
        seed: seeds Python, NumPy, torch and the training env (evaluation envs: ``seed + 10_000``, final ``+ 20_000``).
        frames: env frames to train for.
        out: run directory (``config.json``, ``eval.csv``, ``final_eval.json``, ``checkpoint/``).
        threads: torch intra-op threads (``None``: torch's default).
        resume: continue the run in ``out`` from its checkpoint (none yet: start again from frame 0).
        checkpoint_minutes: wall minutes between checkpoints (one is also written at the end; 0: after every batch).
        overrides: any key of ``RL_ZOO_REACHER`` (tests shrink the budget with them).
    """
    unknown = set(overrides) - set(RL_ZOO_REACHER)
    if unknown:
        raise SystemExit(f"unknown SAC setting(s) {sorted(unknown)}; known: {sorted(RL_ZOO_REACHER)}")
    hp = {**RL_ZOO_REACHER, **overrides}
    if threads:
        torch.set_num_threads(threads)
    keep_freed_memory()  # activations reused from the heap, not faulted in afresh each update
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = find_checkpoint(out) if resume else None
    if not resume and (out / "eval.csv").exists():
        raise SystemExit(f"{out} already holds a run (eval.csv): choose another --out, or --resume it")
    if resume and (out / "final_eval.json").exists():
        raise SystemExit(f"{out} holds a finished run (final_eval.json): nothing to resume")
    config = dict(algorithm="sac", env_id=env_id, seed=seed, frames=frames, threads=threads,
                  episode_cap=episode_cap, eval_interval_frames=eval_interval, eval_episodes=eval_episodes,
                  final_episodes=final_episodes, gsde=False, loss_function="l2", **hp)
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    seed_everything(seed)

    env = make_env(env_id, seed=seed, max_episode_steps=episode_cap)
    actor, qvalue = make_sac(env, hp["hidden_sizes"])
    carry = env.reset()
    with torch.no_grad():  # materialise nothing lazily: run the modules once on a reset state
        actor(carry.clone())
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", alpha_init=hp["alpha_init"],
                   target_entropy=hp["target_entropy"], action_spec=env.action_spec, delay_qvalue=True,
                   deactivate_vmap=True)
    loss.make_value_estimator(gamma=hp["gamma"])
    target = SoftUpdate(loss, tau=hp["tau"])
    optimizer = torch.optim.Adam(loss.parameters(), lr=hp["lr"], fused=True)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(hp["buffer_size"]), batch_size=hp["batch_size"])
    eval_env = make_eval_env(env_id, eval_episodes, seed + 10_000, episode_cap)
    train_recorders, eval_recorders = episode_recorders(env), episode_recorders(eval_env)

    done_frames = updates = last_frames = 0
    next_eval, wall_before = 0, 0.0
    train_returns: list[float] = []
    if checkpoint is not None:
        state = load_checkpoint(checkpoint, {"replay_buffer": buffer})
        saved = {k: v for k, v in state["config"].items() if k != "frames"}
        now = {k: v for k, v in config.items() if k != "frames"}
        if saved != now:
            changed = sorted(k for k in saved.keys() | now.keys() if saved.get(k) != now.get(k))
            raise SystemExit(f"{checkpoint} was written with other settings ({', '.join(changed)}): resume with its own")
        loss.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        c = state["counters"]
        done_frames, updates, last_frames = c["frames"], c["updates"], c["last_eval_frames"]
        next_eval, wall_before = c["next_eval"], c["wall_time_s"]
        train_returns = list(state["train_returns"])
        for recorder, episode in zip(train_recorders, state["envs"]["train"]):
            recorder.restore(episode)  # the training episode where the checkpoint left it
        carry = state["envs"]["carry"]
        for recorder, rng in zip(eval_recorders, state["envs"]["eval_rng"]):
            recorder.set_rng_state(rng)
        set_rng_state(state["rng"])
    log = EvalLog(out, keep_frames=done_frames if checkpoint is not None else None)
    start = time.perf_counter() - wall_before
    last_checkpoint = time.perf_counter()

    def evaluate_now():
        result = evaluate(eval_env, actor, episode_cap)
        recent = train_returns[-10:]
        log.write({
            "frames": done_frames, "updates": updates, "wall_time_s": round(time.perf_counter() - start, 2),
            "return_mean": result.return_mean, "return_std": result.return_std,
            "reward_per_step": result.reward_per_step, "episode_length": result.episode_length,
            "train_return": float(np.mean(recent)) if recent else math.nan,
            "train_episodes": len(train_returns),  # (ended training episodes, as the trainer counts them)
        })
        return result

    def write_checkpoint():
        save_checkpoint(out, {
            "loss": loss.state_dict(), "optimizer": optimizer.state_dict(),
            "counters": {"frames": done_frames, "updates": updates, "last_eval_frames": last_frames,
                         "next_eval": next_eval, "wall_time_s": time.perf_counter() - start},
            "train_returns": train_returns, "rng": rng_state(),
            "envs": {"train": [r.episode_state() for r in train_recorders], "carry": carry,
                     "eval_rng": [r.rng_state() for r in eval_recorders]},
            "env_id": env_id, "config": config,
        }, {"replay_buffer": buffer})

    def collect_batch():
        """``train_freq`` env steps (``Collector``'s batch): random actions while the warm-up lasts."""
        nonlocal carry
        steps = []
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            warm_up = done_frames < hp["learning_starts"]
            for _ in range(hp["train_freq"]):
                td = env.rand_action(carry) if warm_up else actor(carry)
                step, carry = env.step_and_maybe_reset(td)
                steps.append(step)
        return torch.stack(steps)

    bar = tqdm(total=frames, initial=done_frames, unit="frame", dynamic_ncols=True, disable=not progress,
               mininterval=1.0 if sys.stderr.isatty() else 30.0)
    last = None
    try:
        if checkpoint is None:
            last = evaluate_now()
            next_eval = eval_interval
        while done_frames < frames:
            batch = collect_batch()
            done = batch["next", "done"].reshape(-1)
            train_returns += batch["next", "episode_reward"].reshape(-1)[done].tolist()
            buffer.extend(batch)
            done_frames += batch.numel()
            bar.update(batch.numel())
            if done_frames >= hp["learning_starts"]:  # SB3 trains once the random warm-up is collected
                for _ in range(hp["gradient_steps"]):
                    sac_update(loss, optimizer, target, buffer.sample())
                    updates += 1
            if done_frames >= next_eval:
                last, last_frames = evaluate_now(), done_frames
                next_eval = (done_frames // eval_interval + 1) * eval_interval
                bar.set_postfix(eval_return=f"{last.return_mean:.1f}", updates=updates, refresh=False)
            if time.perf_counter() - last_checkpoint >= 60 * checkpoint_minutes:
                write_checkpoint()
                last_checkpoint = time.perf_counter()
        if last_frames != done_frames:  # the curve ends at the last frame, as the trainer's does
            last = evaluate_now()
            last_frames = done_frames
        if last is not None:  # (the bar's last values are the curve's last row)
            bar.set_postfix(eval_return=f"{last.return_mean:.1f}", updates=updates, refresh=False)
        write_checkpoint()
        if not final_episodes:
            return {}
        fseed = final_eval_seed(seed)
        returns, lengths = evaluate_episodes(eval_env, actor, episode_cap, final_episodes, fseed)
        result = summarize(returns, lengths, solved_threshold(env_id), frames=done_frames, updates=updates,
                           seed=fseed).to_dict()
        (out / "final_eval.json").write_text(dumps_statistics(result))
        return result
    finally:
        bar.close()
        env.close()
        eval_env.close()


def default_episode_cap(env_id: str) -> int:
    """The env id's registered episode cap (``TimeLimit``), which the trainer's env configs keep; 1000 where it has none."""
    from qtopt_torchrl.env_ids import check_env_id

    return check_env_id(env_id).max_episode_steps or 1000


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=133156, help="seeds torch, NumPy and the env (the paper's seeds: "
                        "133156, 254306, 369070)")
    parser.add_argument("--frames", type=int, default=300_000, help="env frames to train for (the paper's Reacher budget)")
    parser.add_argument("--out", type=Path, default=Path("runs/sac-reacher"),
                        help="the run's directory: eval.csv, final_eval.json, checkpoint/")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's, every core)")
    parser.add_argument("--env", default="ReacherBulletEnv-v0", help="a Gymnasium id with Box actions")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    parser.add_argument("--checkpoint-minutes", type=float, default=5.0, help="wall minutes between checkpoints")
    parser.add_argument("--episode-cap", type=int, default=None,
                        help="episode cap for training and evaluation (default: the env id's own, as the trainer's "
                             "conf/env files keep it: 150 on Reacher, 1000 on the locomotion envs)")
    parser.add_argument("--eval-interval", type=int, default=2048,
                        help="frames between evaluations (the trainer's eval.interval_frames; 2048 is the paper's)")
    args = parser.parse_args(argv)
    cap = args.episode_cap or default_episode_cap(args.env)
    result = run(args.seed, args.frames, args.out, args.threads, env_id=args.env, episode_cap=cap,
                 eval_interval=args.eval_interval, resume=args.resume, checkpoint_minutes=args.checkpoint_minutes)
    if result:
        print(f"final_eval mean={result['mean']:.2f} stderr={result['stderr']:.2f} episodes={result['episodes']}")


if __name__ == "__main__":
    main()
