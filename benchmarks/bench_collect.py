"""Env frames/s collected with the CEM actor: one env against N envs stepped together, one run.

With N envs in one batched env (``vector``: Gymnasium's SyncVectorEnv under one TorchRL wrapper;
``serial``: TorchRL's SerialEnv; ``parallel``: TorchRL's ParallelEnv, a process per env), the
collector calls the policy once per step for all N states, so the CEM
(64 samples / 6 elites / 2 iterations on a 256x256 critic, bf16 where supported) runs once for N.
Each variant is timed in interleaved windows (the machine is shared) and its best window is kept.

``--steps-per-batch 1,150`` times each batched variant yielding one batched step per batch (the trainer's:
it counts ended episodes after every step) beside yielding 150 steps per batch (one Reacher episode).

``--against CHECKOUT`` times the trainer's own collection instead (``Trainer._rollouts``, no updates, no warm-up:
the default recipe's CEM policy over ``collector.num_envs`` envs) of this checkout and of ``CHECKOUT`` (another
worktree of the repository), each in a process of its own, in alternating windows: the machine's load falls on
both alike. It prints every window, the medians and their ratio.

Usage: python benchmarks/bench_collect.py [--env ReacherBulletEnv-v0] [--num-envs 1,4,8,16]
       [--kinds vector,serial,parallel] [--steps-per-batch 1,50] [--seconds S] [--threads T]
       python benchmarks/bench_collect.py --against ../base [--env reacher] [--repeats 6] [--seconds S] [--threads T]
The last line is ``frames_per_s=<x> ratio_vs_single_env=<y>`` for the fastest variant (with ``--against``:
``frames_per_s=<this> base_frames_per_s=<CHECKOUT's> ratio=<this / CHECKOUT's>``).
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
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


# A worker of --against, run by the checkout's own interpreter path (PYTHONPATH=the checkout): it builds the trainer,
# says "ready", then times a window of its collection for each number of seconds it reads, printing frames/s.
TRAINER_WORKER = r"""
import sys, tempfile, time
sys.path.insert(0, "benchmarks")
from bench_frame import compose_run
from qtopt_torchrl.trainer import Trainer
cfg = compose_run(None, sys.argv[1], [f"threads={sys.argv[2]}", "data.warmup_frames=0", "total_frames=10000000",
                                      "logging.progress=false", "logging.tensorboard=false"])
with tempfile.TemporaryDirectory() as run_dir:
    trainer = Trainer(cfg, run_dir)
    rollouts = trainer._rollouts()
    for _ in range(10):  # (resets, first CEM calls)
        next(rollouts)
    print("ready", flush=True)
    for line in sys.stdin:
        frames, start = 0, time.perf_counter()
        while time.perf_counter() - start < float(line):
            frames += next(rollouts).numel()
        print(frames / (time.perf_counter() - start), flush=True)
"""


def against(base: Path, env: str, repeats: int, seconds: float, threads: int) -> None:
    """The trainer's collection frames/s of this checkout beside ``base``'s, in alternating windows."""
    here = Path(__file__).resolve().parents[1]
    checkouts = {"this": here, "base": base.resolve()}
    workers = {}
    for name, root in checkouts.items():
        env_vars = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": str(threads)}
        workers[name] = subprocess.Popen([sys.executable, "-c", TRAINER_WORKER, env, str(threads)], cwd=root,
                                         env=env_vars, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        for name, worker in workers.items():
            line = worker.stdout.readline()
            while line and line.strip() != "ready":  # (anything the build prints first)
                line = worker.stdout.readline()
            if not line:
                raise SystemExit(f"the {name} worker ({checkouts[name]}) died before it was ready")
        print(f"# trainer collection, env {env}, default recipe, {threads} thread(s); this={here} base={base}")
        fps = {name: [] for name in workers}
        for r in range(repeats):
            order = list(workers) if r % 2 == 0 else list(workers)[::-1]  # (neither always goes first)
            for name in order:
                workers[name].stdin.write(f"{seconds}\n")
                workers[name].stdin.flush()
                fps[name].append(float(workers[name].stdout.readline()))
            print(f"window {r}: this {fps['this'][-1]:.1f} frames/s, base {fps['base'][-1]:.1f} frames/s, "
                  f"ratio {fps['this'][-1] / fps['base'][-1]:.3f}", flush=True)
    finally:
        for worker in workers.values():
            worker.stdin.close()
            worker.wait(timeout=60)
    this, that = statistics.median(fps["this"]), statistics.median(fps["base"])
    ratios = [a / b for a, b in zip(fps["this"], fps["base"])]
    print(f"# medians over {repeats} windows; the windows' ratios range {min(ratios):.3f}-{max(ratios):.3f}")
    print(f"frames_per_s={this:.1f} base_frames_per_s={that:.1f} ratio={this / that:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="ReacherBulletEnv-v0")
    parser.add_argument("--num-envs", default="1,4,8,16", help="comma-separated env counts (1 is the baseline)")
    parser.add_argument("--kinds", default="vector,serial", help="batched envs to time: vector, serial, parallel")
    parser.add_argument("--steps-per-batch", default="1", help="comma-separated steps per collector batch (1: the trainer's)")
    parser.add_argument("--seconds", type=float, default=12.0, help="timed seconds per variant (4 windows)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--against", type=Path, default=None,
                        help="another checkout: time the trainer's collection of both, side by side")
    parser.add_argument("--repeats", type=int, default=6, help="--against: alternating windows per checkout")
    args = parser.parse_args()
    if args.against is not None:  # (--env is then a conf/env name: reacher, pendulum, ...)
        env = "reacher" if args.env == "ReacherBulletEnv-v0" else args.env
        return against(args.against, env, args.repeats, args.seconds, args.threads or 1)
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
