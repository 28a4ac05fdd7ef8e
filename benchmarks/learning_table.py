"""docs/learning.md's table and curves: runs' final evaluations, frames and wall time to a late-curve average, the
critic diagnostic's bias and ranking.

A run directory holds ``eval.csv`` (the trainer's, or ``baseline_sac.py``'s), optionally ``final_eval.json`` and
``diagnose.json`` (``python -m qtopt_torchrl.diagnose RUN --json RUN/diagnose.json``). "Frames to a late-curve
average of X" is the first evaluation at which the mean of the last ``--window`` evaluations (10: about 20k
frames of 10-episode evaluations) reaches X; its wall time is that row's ``wall_time_s``.

Usage: python benchmarks/learning_table.py NAME=RUN_DIR[,RUN_DIR...] [...] [--threshold 18] [--plot PATH.png]

A NAME given several run dirs (one per seed) gets a row per run and a row of their mean [min, max]; its curve
is the mean over the seeds with a min-max band.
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


def summary(name: str, rows: list[dict]) -> dict:
    """The mean [min, max] over a group's runs (seeds) of the final evaluation, the late-curve average and the
    frames and wall time to the threshold (``None`` where a run never reached it)."""
    def span(values):
        return None if any(v is None for v in values) else (float(np.mean(values)), min(values), max(values))

    return {"name": name, "finals": span([r["final"] and r["final"][0] for r in rows]),
            "lates": span([r["late"] for r in rows]), "runs": len(rows),
            "reach_frames": span([r["to_threshold"] and r["to_threshold"][0] for r in rows]),
            "reach_wall": span([r["to_threshold"] and r["to_threshold"][1] / 60 for r in rows])}


def summary_markdown(groups: list[dict], threshold: float, window: int) -> str:
    def fmt(span, scale=1.0, digits=2, unit=""):
        if span is None:
            return "not all"
        mean, lo, hi = (v / scale for v in span)
        return f"{mean:.{digits}f}{unit} [{lo:.{digits}f}, {hi:.{digits}f}]"

    head = (f"| runs | seeds | final (100 ep.) mean [min, max] | last {window} evals | frames to a {window}-eval average "
            f"of {threshold:g} | wall min to it |\n|---|---|---|---|---|---|\n")
    return head + "\n".join(
        f"| {g['name']} | {g['runs']} | {fmt(g['finals'])} | {fmt(g['lates'])} | "
        f"{fmt(g['reach_frames'], 1000, 0, 'k')} | {fmt(g['reach_wall'], 1, 1)} |" for g in groups)


def plot(runs: dict[str, list[Path]], path: Path, threshold: float, title: str, ymin: float | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    kernel = np.ones(5) / 5  # (a 5-evaluation moving average: the 10-episode evaluations are noisy)
    for name, dirs in runs.items():
        curves = [read_curve(run) for run in dirs]
        frames = min((c["frames"] for c in curves), key=len)  # (the shortest run's evaluation frames)
        smooth = np.stack([np.convolve(np.interp(frames, c["frames"], c["returns"]), kernel, mode="valid")
                           for c in curves])
        x = frames[len(kernel) - 1:]
        line, = ax.plot(x, smooth.mean(0), label=f"{name} ({len(dirs)} seed{'s' if len(dirs) > 1 else ''})")
        if len(dirs) > 1:
            ax.fill_between(x, smooth.min(0), smooth.max(0), color=line.get_color(), alpha=0.2, lw=0)
    ax.axhline(threshold, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("environment frames")
    ax.set_ylabel("evaluation return (10 episodes, 5-eval moving average)")
    ax.set_title(title)
    if ymin is not None:  # (the random warm-up's returns would set the scale)
        ax.set_ylim(bottom=ymin)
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
    parser.add_argument("--title", default="ReacherBulletEnv-v0, 300k frames", help="the plot's title (name the seeds where they differ from the legend's counts)")
    parser.add_argument("--ymin", type=float, default=None, help="the plot's lowest return shown")
    args = parser.parse_args(argv)
    runs: dict[str, list[Path]] = {}
    for item in args.runs:
        name, _, paths = item.partition("=")
        if not paths:
            raise SystemExit(f"{item!r}: pass NAME=RUN_DIR[,RUN_DIR...]")
        runs[name] = [Path(p) for p in paths.split(",")]
    rows = {name: [row(name if len(dirs) == 1 else f"{name}: {d.name}", d, args.threshold, args.window) for d in dirs]
            for name, dirs in runs.items()}
    print(markdown([r for group in rows.values() for r in group], args.threshold, args.window))
    groups = [summary(name, group) for name, group in rows.items() if len(group) > 1]
    if groups:
        print("\n" + summary_markdown(groups, args.threshold, args.window))
    if args.plot:
        plot(runs, args.plot, args.threshold, args.title, args.ymin)


if __name__ == "__main__":
    main()
