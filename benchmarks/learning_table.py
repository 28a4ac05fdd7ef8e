"""docs/learning.md's table and curves: runs' final evaluations, frames and wall time to a late-curve average, the
critic diagnostic's bias and ranking.

A run directory holds ``eval.csv`` (the trainer's, or ``baseline_sac.py``'s), optionally ``final_eval.json`` and
``diagnose.json`` (``python -m qtopt_torchrl.diagnose RUN --json RUN/diagnose.json``). "Frames to a late-curve
average of X" is the first evaluation at which the mean of the last ``--window`` evaluations (10: about 20k
frames of 10-episode evaluations) reaches X; its wall time is that row's ``wall_time_s``.

Usage: python benchmarks/learning_table.py NAME=RUN_DIR [NAME=RUN_DIR ...] [--threshold 18] [--plot PATH.png]
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np


def read_curve(run: Path) -> dict:
    """``frames``, ``returns``, ``wall`` arrays of a run's ``eval.csv``."""
    with (run / "eval.csv").open() as f:
        rows = list(csv.DictReader(f))
    return {key: np.array([float(r[col]) for r in rows]) for key, col in
            (("frames", "frames"), ("returns", "return_mean"), ("wall", "wall_time_s"))}


def first_reaching(curve: dict, threshold: float, window: int) -> tuple[float | None, float | None]:
    """``(frames, wall seconds)`` of the first evaluation whose trailing ``window``-mean reaches ``threshold``."""
    returns = curve["returns"]
    for i in range(window - 1, len(returns)):
        if returns[i - window + 1: i + 1].mean() >= threshold:
            return curve["frames"][i], curve["wall"][i]
    return None, None


def row(name: str, run: Path, threshold: float, window: int) -> dict:
    """One table row for the run in ``run``."""
    curve = read_curve(run)
    final = json.loads((run / "final_eval.json").read_text()) if (run / "final_eval.json").exists() else None
    diagnosis = json.loads((run / "diagnose.json").read_text()) if (run / "diagnose.json").exists() else None
    frames, wall = first_reaching(curve, threshold, window)
    return {
        "name": name,
        "frames": int(curve["frames"][-1]),
        "final": None if final is None else (final["mean"], final["stderr"]),
        "late": float(curve["returns"][-window:].mean()),
        "to_threshold": None if frames is None else (int(frames), wall),
        "wall_min": curve["wall"][-1] / 60,
        "bias": None if diagnosis is None else diagnosis["greedy"]["bias_mean"],
        "spearman": None if diagnosis is None else diagnosis["ranking"]["spearman_mean"],
        "agreement": None if diagnosis is None else diagnosis["ranking"]["best_action_agreement"],
        "spread": None if diagnosis is None else (diagnosis["ranking"]["true_spread_mean"],
                                                   diagnosis["ranking"]["predicted_spread_mean"]),
    }


def markdown(rows: list[dict], threshold: float, window: int) -> str:
    head = (f"| run | frames | final (100 ep.) | last {window} evals | frames (wall min) to a {window}-eval average "
            f"of {threshold:g} | wall min | bias | Spearman | best-action agr. | spread true / pred. |\n"
            "|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        final = "-" if r["final"] is None else f"{r['final'][0]:.2f} ± {r['final'][1]:.2f}"
        reach = "not reached" if r["to_threshold"] is None else f"{r['to_threshold'][0] / 1000:.0f}k ({r['to_threshold'][1] / 60:.1f})"
        diag = ["-"] * 4 if r["bias"] is None else [f"{r['bias']:+.2f}", f"{r['spearman']:.2f}", f"{r['agreement']:.2f}",
                                                    f"{r['spread'][0]:.2f} / {r['spread'][1]:.2f}"]
        lines.append(f"| {r['name']} | {r['frames'] / 1000:.0f}k | {final} | {r['late']:.2f} | {reach} | "
                     f"{r['wall_min']:.1f} | " + " | ".join(diag) + " |")
    return head + "\n".join(lines)


def plot(runs: dict[str, Path], path: Path, threshold: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, run in runs.items():
        curve = read_curve(run)
        kernel = np.ones(5) / 5  # (a 5-evaluation moving average: the 10-episode evaluations are noisy)
        smooth = np.convolve(curve["returns"], kernel, mode="valid")
        ax.plot(curve["frames"][len(kernel) - 1:], smooth, label=name)
    ax.axhline(threshold, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("environment frames")
    ax.set_ylabel("evaluation return (10 episodes, 5-eval moving average)")
    ax.set_title("ReacherBulletEnv-v0, seed 133156")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="NAME=RUN_DIR")
    parser.add_argument("--threshold", type=float, default=18.0)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--plot", type=Path, default=None)
    args = parser.parse_args(argv)
    runs = {}
    for item in args.runs:
        name, _, path = item.partition("=")
        if not path:
            raise SystemExit(f"{item!r}: pass NAME=RUN_DIR")
        runs[name] = Path(path)
    print(markdown([row(n, p, args.threshold, args.window) for n, p in runs.items()], args.threshold, args.window))
    if args.plot:
        plot(runs, args.plot, args.threshold)


if __name__ == "__main__":
    main()
