"""Where one update of ``baseline_sac.py`` goes: CPU ms per update of TorchRL's SACLoss at rl-zoo's Reacher settings.

Variants are built in one process and timed in interleaved windows (the machine is shared), by wall time and by
the thread's CPU time (what the update costs, whatever else runs): ``vmap`` (``SACLoss``'s default, the twin
critics vmapped) against ``loop`` (``deactivate_vmap=True``), Adam's ``for``-loop against ``fused``, and ``bf16``
(the loss under CPU autocast, not what the baseline runs). ``--profile VARIANT`` prints torch.profiler's top operators
for one variant (the baseline's: ``loop+fused``; before: ``vmap``); ``--system-malloc`` leaves glibc's thresholds alone
(``allocator.keep_freed_memory`` is process-wide: compare in two processes).

Usage: python benchmarks/profile_sac.py [--variants vmap,loop,loop+fused] [--windows 6] [--updates 20] [--profile loop+fused]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer  # noqa: E402
from torchrl.objectives import SACLoss, SoftUpdate  # noqa: E402

from baseline_sac import RL_ZOO_REACHER, make_sac, sac_update  # noqa: E402
from qtopt_torchrl.allocator import keep_freed_memory  # noqa: E402
from qtopt_torchrl.envs import make_env  # noqa: E402


def make_update(env, data, variant: str):
    """One SAC update (sample, loss, backward, Adam, Polyak) as the baseline runs it, in ``variant``."""
    hp = RL_ZOO_REACHER
    torch.manual_seed(0)
    actor, qvalue = make_sac(env, hp["hidden_sizes"])
    with torch.no_grad():
        actor(env.reset())
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", alpha_init=hp["alpha_init"],
                   target_entropy=hp["target_entropy"], action_spec=env.action_spec, delay_qvalue=True,
                   deactivate_vmap="loop" in variant)
    loss.make_value_estimator(gamma=hp["gamma"])
    target = SoftUpdate(loss, tau=hp["tau"])
    optimizer = torch.optim.Adam(loss.parameters(), lr=hp["lr"], fused="fused" in variant)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=hp["batch_size"])
    buffer.extend(data)

    def update():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled="bf16" in variant):
            sac_update(loss, optimizer, target, buffer.sample())

    return update


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="vmap,loop,loop+fused")
    parser.add_argument("--windows", type=int, default=6)
    parser.add_argument("--updates", type=int, default=20, help="updates per window")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--system-malloc", action="store_true")
    parser.add_argument("--profile", metavar="VARIANT", help="torch.profiler's top operators of this variant")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not args.system_malloc:
        keep_freed_memory()
    env = make_env("ReacherBulletEnv-v0", seed=0, max_episode_steps=150)
    data = env.rollout(2000, break_when_any_done=False)
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        update = make_update(env, data, args.profile)
        for _ in range(10):
            update()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(args.updates):
                update()
        print(f"{args.profile}: over {args.updates} updates")
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
        return
    variants = args.variants.split(",")
    updates = {v: make_update(env, data, v) for v in variants}
    for update in updates.values():
        for _ in range(5):  # warm-up: Adam's state, the allocator's pools
            update()
    times = {v: [] for v in variants}
    for _ in range(args.windows):
        for v in variants:
            wall, cpu = time.perf_counter(), time.thread_time()
            for _ in range(args.updates):
                updates[v]()
            times[v].append(((time.perf_counter() - wall) * 1e3 / args.updates,
                             (time.thread_time() - cpu) * 1e3 / args.updates))
    for v, t in times.items():
        wall, cpu = sorted(w for w, _ in t), sorted(c for _, c in t)
        print(f"{v:14s} wall ms/update: best {wall[0]:.1f} median {wall[len(wall) // 2]:.1f} | "
              f"cpu ms/update: best {cpu[0]:.1f} median {cpu[len(cpu) // 2]:.1f} "
              f"({1e3 / cpu[len(cpu) // 2]:.0f} updates/s of one core)")


if __name__ == "__main__":
    main()
