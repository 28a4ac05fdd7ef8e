"""Compute and time per environment frame of whole training runs: the lean recipe, tuned_v1 and the paper's, one run.

    python benchmarks/bench_frame.py [--frames 4800] [--threads T] [--env reacher] [--recipes lean,tuned_v1,paper]

Per frame a run acts (one CEM per env step, ``collector.num_envs`` states at once) and, once its warm-up is over,
trains (``training.updates_per_rollout`` updates per ended rollout: one per frame in the tuned recipes, 32 per
150-step episode in the paper's). For each recipe this script builds the real ``Trainer`` and

- **counts** the compute of one acting step and of one update, 
  (``FlopCount``, with torch's formulas: the matmul FLOPs of every critic pass: the searches' scoring, the targets' re-scores, the gradient step's
  forward and backward) and by counting the (state, action) pairs the critic scores; the counts run in fp32
  (``precision.cem=fp32``: oneDNN's bf16 calls are opaque to the counter; the FLOPs are the same);
- **times** a run: ``total_frames`` = warm-up + ``--frames``, no evaluations but the one at frame 0, no final
  evaluation, the run's own precision; frames/s is the frames after the warm-up over the wall time after it.

Per recipe one line; the last line is ``gflop_per_frame=<x> ratio_vs_tuned_v1=<y> frames_per_s=<z>`` for the first
recipe (the default). Run it alone: a second process on a 2-core machine halves what it measures.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402
from torch.utils.flop_counter import flop_registry  # noqa: E402

import qtopt_torchrl.config  # noqa: E402,F401  (the config resolvers)
from qtopt_torchrl.data.collection import collector_state  # noqa: E402
from qtopt_torchrl.fast import Backend  # noqa: E402
from qtopt_torchrl.fast import update as plain_update_module  # noqa: E402
from qtopt_torchrl.machine import describe  # noqa: E402
from qtopt_torchrl.modules import cem as cem_module  # noqa: E402
from qtopt_torchrl.objectives import qtopt as qtopt_module  # noqa: E402
from qtopt_torchrl.trainer import Trainer  # noqa: E402


def compose_run(recipe: str | None, env: str, overrides: list[str]):
    """The composed config of ``recipe`` (``paper``: ``variant=vanilla``; ``None``: the default's) on ``env``."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        variant = [] if recipe is None else ["variant=vanilla"] if recipe == "paper" else [f"recipe={recipe}"]
        return compose(config_name="config", overrides=[f"env={env}", *variant, *overrides])


class FlopCount(TorchDispatchMode):
    """The FLOPs of every op torch's flop counter has a formula for (matmuls, convolutions, attention), counted as
    ``FlopCounterMode`` counts them, without its module tracker (which trips over TensorDict modules)."""

    def __init__(self):
        super().__init__()
        self.total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.total += formula(*args, **kwargs, out_val=out)
        return out


class ScoredPairs:
    """Counts the (state, action) pairs the critic scores: every search's candidates (``critic_scorer``) and every
    ``QTOptLoss.q`` row (the targets' re-scores, the gradient step's forward), or on the update on plain tensors
    (``fast.update.PlainUpdate``, which the searched targets take in fp32) every ``plain_forward`` row there."""

    def __init__(self):
        self.count = 0

    def __enter__(self):
        self._scorer, self._q = cem_module.critic_scorer, qtopt_module.QTOptLoss.q
        self._plain_forward = plain_update_module.plain_forward
        counter = self

        def scorer(*args, **kwargs):
            inner = counter._scorer(*args, **kwargs)

            def score(actions):
                counter.count += actions.shape[:-1].numel()
                return inner(actions)
            return score

        def q(loss, network, observation, action):
            counter.count += action.shape[:-1].numel()
            return counter._q(loss, network, observation, action)

        def plain_forward(layers, observation, action, *trunk):
            counter.count += action.shape[:-1].numel()
            return counter._plain_forward(layers, observation, action, *trunk)

        cem_module.critic_scorer = qtopt_module.critic_scorer = plain_update_module.critic_scorer = scorer
        qtopt_module.QTOptLoss.q = q
        plain_update_module.plain_forward = plain_forward
        return self

    def __exit__(self, *exc):
        cem_module.critic_scorer = qtopt_module.critic_scorer = plain_update_module.critic_scorer = self._scorer
        qtopt_module.QTOptLoss.q = self._q
        plain_update_module.plain_forward = self._plain_forward


def counted(recipe: str, env: str, common: list[str]) -> dict:
    """FLOPs and scored pairs of one acting step and one update, per frame, in fp32."""
    cfg = compose_run(recipe, env, [*common, "precision.cem=fp32", "total_frames=100000"])
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(cfg, run_dir)
        rollouts = trainer._rollouts()
        while len(trainer.data) < max(cfg.batch_size, 2048):  # random frames into the buffer (the warm-up's)
            trainer._ingest(next(rollouts), 0)
        td = collector_state(trainer.collector)["carrier"]  # (the next step's observations)
        with FlopCount() as acting_flops, ScoredPairs() as acting_pairs, torch.no_grad():
            trainer.actor(td.clone())
        for _ in range(3):  # (past any first-call setup)
            trainer.update()
        with FlopCount() as update_flops, ScoredPairs() as update_pairs:
            trainer.update()
        rollouts.close()
    num_envs = trainer.num_envs
    rollout_frames = cfg.data.rollout_frames or trainer.episode_cap  # (Reacher: every episode lasts 150 steps)
    updates_per_frame = cfg.training.updates_per_rollout / rollout_frames
    flops = acting_flops.total / num_envs + update_flops.total * updates_per_frame
    pairs = acting_pairs.count / num_envs + update_pairs.count * updates_per_frame
    return dict(gflop_per_frame=flops / 1e9, pairs_per_frame=pairs, updates_per_frame=updates_per_frame,
                update_gflop=update_flops.total / 1e9, update_pairs=update_pairs.count,
                acting_pairs_per_state=acting_pairs.count / num_envs)


def timed(recipe: str, env: str, common: list[str], frames: int) -> float:
    """Frames per second of a real run past its warm-up (the run's own precision)."""
    probe = compose_run(recipe, env, common)
    warmup = int(probe.data.warmup_frames)
    overrides = [*common, f"total_frames={warmup + frames}", f"eval.interval_frames={10 * (warmup + frames)}",
                 "eval.final_episodes=0", "checkpoint.interval_minutes=null", "logging.progress=false",
                 "logging.tensorboard=false"]
    cfg = compose_run(recipe, env, overrides)
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(cfg, run_dir)
        ingest, marks = trainer._ingest, {}

        def timed_ingest(rollout, offline_frames):
            out = ingest(rollout, offline_frames)
            if "start" not in marks and trainer.frames >= warmup:
                marks["start"], marks["frames"] = time.perf_counter(), trainer.frames
            return out

        trainer._ingest = timed_ingest
        with contextlib.redirect_stdout(io.StringIO()):  # (the end-of-run summary)
            trainer.train()
        end = time.perf_counter()
    return (trainer.frames - marks["frames"]) / (end - marks["start"])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=4800,
                        help="frames timed after each run's warm-up (a multiple of a rollout of every env: 8 x 150 on Reacher)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: every core)")
    parser.add_argument("--env", default="reacher", help="env config (conf/env/<name>.yaml)")
    parser.add_argument("--recipes", default="lean,tuned_v1,paper",
                        help="comma-separated; the first is the one the last line reports (paper: variant=vanilla)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="overrides of the first recipe (a candidate: --set stabilizers.twin=true)")
    parser.add_argument("--count-only", action="store_true", help="count the compute, time nothing")
    args = parser.parse_args(argv)
    threads = args.threads or os.cpu_count()
    torch.set_num_threads(threads)
    common = [f"threads={threads}"]
    machine = describe(torch.device("cpu"), Backend.choose("auto", "cpu"))
    print(f"machine: {platform.processor() or machine.get('cpu')}, SIMD {machine.get('cpu_capability')}, CEM scoring "
          f"{machine.get('cem_scoring')}, torch {torch.__version__}, {threads} thread(s), env {args.env}")
    results = {}
    for i, recipe in enumerate(args.recipes.split(",")):
        overrides = [*common, *args.set] if i == 0 else common
        c = counted(recipe, args.env, overrides)
        fps = float("nan") if args.count_only else timed(recipe, args.env, overrides, args.frames)
        results[recipe] = (c, fps)
        print(f"{recipe}: {c['gflop_per_frame']:.3f} GFLOP/frame ({c['pairs_per_frame']:,.0f} critic evaluations: "
              f"{c['updates_per_frame']:.3g} updates of {c['update_pairs']:,} and {c['acting_pairs_per_state']:,.0f} "
              f"acting); {fps:.1f} frames/s after the warm-up", flush=True)
    first = args.recipes.split(",")[0]
    c, fps = results[first]
    base = results.get("tuned_v1")
    ratio = base[0]["gflop_per_frame"] / c["gflop_per_frame"] if base else float("nan")
    print(f"gflop_per_frame={c['gflop_per_frame']:.4f} ratio_vs_tuned_v1={ratio:.2f} frames_per_s={fps:.1f}")


if __name__ == "__main__":
    main()
