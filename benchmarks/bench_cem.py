"""One Bellman target's CEM at paper settings, and one scoring pass, on each bf16 CPU path.

Per call over 256 states (CEM 64/6/2, 256x256 critic), the variants taking turns in windows in one
process, each variant's best window:
- ``score``: one scoring pass over ``[256, 64]`` candidates: the fused AMX kernel (``fast/kernel.py``)
  against oneDNN's three calls (``precision.fused=false``);
- ``cem``: the whole CEM: the kernel's (``FusedScorer.maximize``: one state per thread), ``cem_maximize``'s
  torch loop over the kernel's scoring, and that loop over oneDNN's (the default until session 5);
- ``quantile``: Q2R-Opt's quantile Huber loss over 256 x 100 x 100 pairs, forward and backward: the
  kernel against the torch formula.

Usage: python benchmarks/bench_cem.py [--calls N] [--env reacher|halfcheetah] [--threads T]
The last line is ``cem_ms=<x> ratio_vs_onednn_loop=<y>``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from qtopt_torchrl.allocator import keep_freed_memory  # noqa: E402
from qtopt_torchrl.modules import CEMConfig, MLPCritic, cem_maximize  # noqa: E402
from qtopt_torchrl.fast import Backend  # noqa: E402
from qtopt_torchrl.fast import kernel as fused  # noqa: E402
from qtopt_torchrl.fast.quantile import fused_quantile_huber_loss  # noqa: E402
from qtopt_torchrl.objectives.functional import quantile_huber_loss  # noqa: E402

SIZES = {"reacher": (9, 2), "halfcheetah": (26, 6)}


class TorchLoop:
    """A scorer without ``maximize``: ``cem_maximize`` runs its torch loop over it."""

    def __init__(self, score):
        self.score = score

    def __call__(self, actions):
        return self.score(actions)


def timed(variants: dict, calls: int, rounds: int = 10) -> dict[str, float]:
    """ms per call of each variant: the variants take turns in ``rounds`` windows of ``calls / rounds``
    timed calls (each window after two untimed calls: a variant's first calls after another's find the
    other's data in the caches, which a run never does); a variant's time is its best window's mean, the
    least disturbed on a shared machine (as ``bench_update.py``)."""
    best = dict.fromkeys(variants, float("inf"))
    per_window = max(calls // rounds, 1)
    for _ in range(rounds):
        for name, fn in variants.items():
            fn(), fn()
            start = time.perf_counter()
            for _ in range(per_window):
                fn()
            best[name] = min(best[name], (time.perf_counter() - start) * 1e3 / per_window)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--env", default="reacher", choices=sorted(SIZES))
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    keep_freed_memory()
    if fused._library() is None:
        raise SystemExit("bench_cem: the fused AMX kernel does not run on this machine (it needs AMX-BF16 and a C compiler)")
    torch.manual_seed(0)
    obs_dim, act_dim = SIZES[args.env]
    critic = MLPCritic(obs_dim, act_dim, [256, 256])
    states, low, high, config = torch.randn(256, obs_dim), -torch.ones(act_dim), torch.ones(act_dim), CEMConfig()
    candidates = torch.rand(256, 64, act_dim) * 2 - 1
    kernel, onednn = Backend.choose("bf16", "cpu"), Backend.choose("bf16", "cpu", fused=False)  # (precision.fused)
    print(f"# {args.env} (obs {obs_dim}, act {act_dim}), 256 states, CEM 64/6/2, critic 256x256, {torch.get_num_threads()} threads")
    with torch.no_grad():
        score = timed(
            {
                "kernel": lambda: kernel.scorer(critic, states)(candidates),
                "onednn": lambda: onednn.scorer(critic, states)(candidates),
            },
            args.calls,
        )
        print(f"score (with the scorer's set-up): kernel {score['kernel']:.3f} ms, oneDNN {score['onednn']:.3f} ms "
              f"({score['onednn'] / score['kernel']:.2f}x)")
        cem = timed(
            {
                "kernel": lambda: cem_maximize(kernel.scorer(critic, states), low, high, 256, config),
                "loop+kernel": lambda: cem_maximize(TorchLoop(kernel.scorer(critic, states)), low, high, 256, config),
                "loop+onednn": lambda: cem_maximize(onednn.scorer(critic, states), low, high, 256, config),
            },
            args.calls,
        )
        print(f"cem: kernel {cem['kernel']:.3f} ms; torch loop over the kernel's scoring {cem['loop+kernel']:.3f} ms; "
              f"torch loop over oneDNN's {cem['loop+onednn']:.3f} ms")
    pred = torch.randn(256, 100, requires_grad=True)
    target, taus = torch.randn(256, 100), (torch.arange(100) + 0.5) / 100

    def quantile(fused: bool):
        loss = fused_quantile_huber_loss(pred, target, taus, 1.0) if fused else None
        (quantile_huber_loss(pred, target, taus, 1.0) if loss is None else loss).mean().backward()

    q = timed({"kernel": lambda: quantile(True), "torch": lambda: quantile(False)}, max(args.calls // 4, 10), rounds=5)
    print(f"quantile Huber loss, 256 x 100 x 100 pairs, forward + backward: kernel {q['kernel']:.3f} ms, "
          f"torch {q['torch']:.3f} ms ({q['torch'] / q['kernel']:.1f}x)")
    print(f"cem_ms={cem['kernel']:.3f} ratio_vs_onednn_loop={cem['loop+onednn'] / cem['kernel']:.2f}")


if __name__ == "__main__":
    main()
