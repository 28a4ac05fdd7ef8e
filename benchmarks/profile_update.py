"""Where one QT-Opt update's time goes: wall time per phase of the library's general update, paper settings.

The general update is the one every configuration can run (replay buffer, loss module, autograd); the
trainer runs the default configuration's on plain tensors instead (``fast.update.PlainUpdate``), one
call with no phases to time apart: ``bench_update.py`` compares the two (``project`` and ``general``).

The phases are the trainer's, in its order: sample the data buffer, compute the Bellman targets (the CEM
over theta1, the fp32 re-score by theta1 and theta2), write the training buffer, sample it, the loss,
backward, gradient clipping and Adam (one step: ``objectives.optim``), the Polyak / lag update (the training-buffer write and sample only
with ``--through-buffer``: the trainer skips them for the paper's one-batch buffer). Unlike ``bench_update.py`` this runs one
variant per process, as the trainer does, so allocation effects show as they would in a run:
compare with ``--system-malloc``.

Usage: python benchmarks/profile_update.py [--updates N] [--env reacher|halfcheetah] [--system-malloc]
       [--precision auto|fp32|bf16] [--threads T] [--through-buffer] [--compile]
       [--agent qtopt|q2r_opt|q2f_opt|q2f_opt_first]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_update import SIZES, update_parts  # noqa: E402

from qtopt_torchrl.allocator import keep_freed_memory  # noqa: E402
from qtopt_torchrl.fast import Backend  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=300, help="timed updates (after 30 warm-up ones)")
    parser.add_argument("--env", default="reacher", choices=sorted(SIZES))
    parser.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"])
    parser.add_argument("--agent", default="qtopt", choices=["qtopt", "q2r_opt", "q2f_opt", "q2f_opt_first"],
                        help="the critic and loss (bench_update.make_critic's paper-sized ones)")
    parser.add_argument("--system-malloc", action="store_true", help="leave glibc's allocator thresholds alone")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--compile", action="store_true", help="precision.compile (compiled_target_cem)")
    parser.add_argument(
        "--through-buffer", action="store_true",
        help="write each Bellman batch to the training buffer and sample it back, as before session 4 "
        "(the trainer skips that round trip for the paper's one-batch buffer)",
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    kept = False if args.system_malloc else keep_freed_memory()
    torch.manual_seed(0)
    backend = Backend.choose(args.precision, "cpu", compile=args.compile)  # (precision.fused on: the default)
    loss, updater, optimizer, training, bellman = update_parts(*SIZES[args.env], backend, args.agent)

    phases: dict[str, float] = {}

    def timed(name, fn):
        start = time.perf_counter()
        out = fn()
        phases[name] = phases.get(name, 0.0) + time.perf_counter() - start
        return out

    through = args.through_buffer or not bellman.holds_one_batch

    def update():
        batch = timed("sample data buffer", bellman.sample)
        batch.set("target_value", timed("Bellman targets (CEM + re-score)", lambda: loss.compute_target(batch)))
        if through:
            timed("write training buffer", lambda: training.extend(batch))
            batch = timed("sample training buffer", training.sample)
        out = timed("loss", lambda: loss(batch))
        timed("zero_grad", lambda: optimizer.zero_grad(set_to_none=True))
        timed("backward", out["loss_value"].backward)
        timed("clip + Adam", optimizer.step)
        timed("Polyak / lag", updater.step)

    for _ in range(30):
        update()
    phases.clear()
    for _ in range(args.updates):
        update()
    total = sum(phases.values())
    print(
        f"# {args.env}, {args.agent}, precision {args.precision}, compile {args.compile}, {torch.get_num_threads()} threads, "
        f"freed memory kept: {kept}, training buffer {'written and sampled' if through else 'skipped (one batch)'}"
    )
    for name, seconds in phases.items():
        print(f"{name:34s} {seconds / args.updates * 1e3:6.2f} ms  {seconds / total:5.1%}")
    print(f"{'total':34s} {total / args.updates * 1e3:6.2f} ms  -> {args.updates / total:.1f} updates/s")


if __name__ == "__main__":
    main()
