"""Replay cost: prioritized (TorchRL sum tree) against uniform sampling, one run.

1. ``sample + priority update`` at batch 256 from a data buffer of 500k Reacher-sized transitions;
2. the whole update step (Bellman update + gradient step + priority routing) with PER on the data
   buffer against uniform replay, at paper settings (batch 256, CEM 64/6/2, 256x256 critic).

Usage: python benchmarks/bench_replay.py [--seconds S] [--threads T] [--capacity N]
The last line is ``per_sample_update_per_s=<x> ratio_vs_uniform=<y> update_step_ratio=<z>``.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_update import BATCH, CEM, HIDDEN, compare, random_transitions  # noqa: E402
from qtopt_torchrl.bellman import BellmanUpdater  # noqa: E402
from qtopt_torchrl.data import PERConfig, make_data_buffer, make_training_buffer, route_priorities  # noqa: E402
from qtopt_torchrl.fast import Backend  # noqa: E402
from qtopt_torchrl.modules import MLPCritic  # noqa: E402
from qtopt_torchrl.objectives import PolyakLagUpdate, QTOptLoss  # noqa: E402


def filled_buffer(capacity: int, per: PERConfig | None):
    buffer = make_data_buffer(capacity, BATCH, per=per)
    chunk = 50_000
    for _ in range(capacity // chunk):
        buffer.extend(random_transitions(chunk, 9, 2))
    return buffer


def sample_and_update(buffer, prioritized: bool):
    def step():
        batch = buffer.sample()
        if prioritized:
            buffer.update_priority(batch["index"], torch.rand(BATCH) * 10)

    return step


def update_step(per: PERConfig | None):
    critic = MLPCritic(9, 2, HIDDEN)
    loss = QTOptLoss(critic, -torch.ones(2), torch.ones(2), cem=CEM, backend=Backend.choose("auto", "cpu"))
    updater = PolyakLagUpdate(loss, tau=0.005, lag=100)
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-4)
    data = filled_buffer(100_000, per)
    training = make_training_buffer(BATCH, BATCH)
    bellman = BellmanUpdater(loss, data, training, BATCH)

    def step():
        bellman.update()
        batch = training.sample()
        out = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        out["loss_value"].backward()
        optimizer.step()
        updater.step()
        if per is not None:
            route_priorities(batch, [data], training)

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="timed seconds per variant (over 5 interleaved windows)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--capacity", type=int, default=500_000, help="transitions in the data buffer")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(
        f"# {os.cpu_count()} cpus, torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}; batch {BATCH}, capacity {args.capacity}"
    )
    # (each pair timed round-robin, so both sides see the same background load)
    sampling = compare({"uniform": (sample_and_update(filled_buffer(args.capacity, None), False), False),
                        "per": (sample_and_update(filled_buffer(args.capacity, PERConfig()), True), False)},
                       args.seconds)
    uniform, per = sampling["uniform"], sampling["per"]
    print(f"sample+update: uniform {uniform:.0f}/s, PER {per:.0f}/s")
    steps = compare({"uniform": (update_step(None), False), "per": (update_step(PERConfig()), False)}, args.seconds)
    step_uniform, step_per = steps["uniform"], steps["per"]
    print(f"update step: uniform {step_uniform:.1f}/s, PER (data buffer) {step_per:.1f}/s")
    print(
        f"per_sample_update_per_s={per:.0f} ratio_vs_uniform={per / uniform:.2f} "
        f"update_step_ratio={step_per / step_uniform:.2f}"
    )


if __name__ == "__main__":
    main()
