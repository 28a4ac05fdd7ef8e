"""Env frames/s collected with the CEM actor: one env against N envs stepped together, one run.

With N envs in one batched env (``vector``: Gymnasium's SyncVectorEnv under one TorchRL wrapper;
``serial``: TorchRL's SerialEnv; ``parallel``: TorchRL's ParallelEnv, a process per env), the
collector calls the policy once per step for all N states, so the CEM
(64 samples / 6 elites / 2 iterations on a 256x256 critic, bf16 where supported) runs once for N.
Each variant is timed in interleaved windows (the machine is shared) and its best window is kept.

``--steps-per-batch 1,150`` times each batched variant yielding one batched step per batch (the trainer's:
it counts ended episodes after every step) beside yielding 150 steps per batch (one Reacher episode).

Usage: python benchmarks/bench_collect.py [--env ReacherBulletEnv-v0] [--num-envs 1,4,8,16]
       [--kinds vector,serial,parallel] [--steps-per-batch 1,50] [--seconds S] [--threads T]
The last line is ``frames_per_s=<x> ratio_vs_single_env=<y>`` for the fastest variant.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl.collectors import Collector  # noqa: E402

from qtopt_torchrl.allocator import keep_freed_memory  # noqa: E402
from qtopt_torchrl.envs import env_dims, make_batched_env, make_env  # noqa: E402
from qtopt_torchrl.fast import Backend  # noqa: E402
from qtopt_torchrl.modules import CEMConfig, make_actor, make_critic  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

AGENT = OmegaConf.create({"critic": "mlp", "hidden_sizes": [256, 256]})


def collector_for(env_id: str, num_envs: int, kind: str, steps_per_batch: int = 50):
    """A collector yielding ``num_envs * steps_per_batch`` frames per batch from the CEM policy."""
    env = make_env(env_id, seed=0) if num_envs == 1 else make_batched_env(env_id, num_envs, 0, kind=kind)
    obs_dim, act_dim = env_dims(env)
    critic = make_critic(AGENT, obs_dim, act_dim)
    actor = make_actor(critic, env.action_spec, CEMConfig(), "auto", backend=Backend.choose("auto", "cpu"))
    collector = Collector(
        env, actor, frames_per_batch=num_envs * steps_per_batch, total_frames=-1, auto_register_policy_transforms=False
    )
    return collector, iter(collector)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="ReacherBulletEnv-v0")
    parser.add_argument("--num-envs", default="1,4,8,16", help="comma-separated env counts (1 is the baseline)")
    parser.add_argument("--kinds", default="vector,serial", help="batched envs to time: vector, serial, parallel")
    parser.add_argument("--steps-per-batch", default="1", help="comma-separated steps per collector batch (1: the trainer's)")
    parser.add_argument("--seconds", type=float, default=12.0, help="timed seconds per variant (4 windows)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the trainer does
    torch.manual_seed(0)
    print(
        f"# machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; env {args.env}; CEM 64/6/2, critic 256x256, precision auto"
    )
    counts = [int(n) for n in args.num_envs.split(",")]
    if 1 not in counts:
        counts.insert(0, 1)
    steps = [int(t) for t in args.steps_per_batch.split(",")]
    variants = {"single": (1, None, steps[0])}
    for kind in args.kinds.split(","):
        for t in steps:
            variants.update({f"{kind} x{n}, {t} steps/batch": (n, kind, t) for n in counts if n > 1})
    iterators = {name: collector_for(args.env, n, kind, t) for name, (n, kind, t) in variants.items()}
    best = dict.fromkeys(variants, 0.0)
    for name, (_, it) in iterators.items():
        next(it)  # warm-up: resets, first CEM calls
    rounds = 4
    for _ in range(rounds):
        for name, (_, it) in iterators.items():
            frames, start = 0, time.perf_counter()
            while time.perf_counter() - start < args.seconds / rounds or frames == 0:
                frames += next(it).numel()
            best[name] = max(best[name], frames / (time.perf_counter() - start))
    for collector, _ in iterators.values():
        collector.shutdown()
    for name, fps in best.items():
        print(f"{name}: {fps:.0f} frames/s ({fps / best['single']:.2f}x single)")
    top = max(best, key=best.get)
    print(f"# fastest: {top}")
    print(f"frames_per_s={best[top]:.0f} ratio_vs_single_env={best[top] / best['single']:.2f}")


if __name__ == "__main__":
    main()
