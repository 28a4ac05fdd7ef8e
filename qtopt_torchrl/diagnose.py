"""The critic diagnostic on a checkpoint (``qtopt_torchrl.diagnosis`` says what it measures).

    python -m qtopt_torchrl.diagnose RUN_DIR_OR_CHECKPOINT [--states 40] [--actions 9] [--episodes 4]
        [--seed S] [--tolerance 1e-3] [--json PATH] [--per-state]

JSON on stdout (and ``--json``). During training: ``diagnose.interval_frames`` (``conf/config.yaml``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from qtopt_torchrl.cli import main_guard, silence_c_stdout
from qtopt_torchrl.diagnosis import diagnose


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m qtopt_torchrl.diagnose", description=__doc__.splitlines()[0])
    parser.add_argument("path", type=Path, help="a run directory or its checkpoint directory")
    parser.add_argument("--states", type=int, default=40, help="states probed (default 40)")
    parser.add_argument("--actions", type=int, default=9, help="actions per state, the greedy one included (default 9)")
    parser.add_argument("--episodes", type=int, default=4, help="greedy episodes the states come from (default 4)")
    parser.add_argument("--seed", type=int, default=None, help="seed (default: the run's seed + 30000)")
    parser.add_argument("--tolerance", type=float, default=1e-3, help="discounted weight left out after the horizon")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--json", type=Path, default=None, help="also write the result to this JSON file")
    parser.add_argument("--per-state", action="store_true", help="include every state's numbers")
    args = parser.parse_args(argv)
    silence_c_stdout()
    with main_guard():
        from qtopt_torchrl.evaluate import load_agent

        if args.threads:
            torch.set_num_threads(args.threads)
        cfg, trainer = load_agent(args.path)
        trainer.eval_env.close()
        seed = cfg.seed + 30_000 if args.seed is None else args.seed
        result = diagnose(trainer, args.states, args.actions, args.episodes, seed, args.tolerance, args.per_state)
        result = {"checkpoint": str(args.path), **result}
        text = json.dumps(result, indent=2)
        print(text)
        if args.json:
            args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
