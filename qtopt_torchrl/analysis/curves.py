"""Learning curves as the paper draws them (section 4).

Each run directory holds ``eval.csv`` and its resolved ``config.yaml``. Runs that differ only in
their seed form one curve: the mean over seeds of the evaluation return against frames, with a
min-max band, both smoothed by a Savitzky-Golay filter (window 15, order 4).
"""
from __future__ import annotations

import csv
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from scipy.signal import savgol_filter

from qtopt_torchrl.errors import ConfigError

# Config keys that name a curve (what the ablations vary); the seed is what a curve averages over.
LABEL_KEYS = ("env.name", "agent.name", "loss.name", "replay.name", "exploration.name", "data.mode")


@dataclass
class RunCurve:
    """One run's evaluation curve and config."""

    path: Path
    config: dict
    frames: np.ndarray
    returns: np.ndarray
    wall_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def label(self) -> str:
        return " ".join(str(_get(self.config, k)) for k in LABEL_KEYS if _get(self.config, k) is not None)


def _get(config: dict, dotted: str):
    node = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def load_run(path: Path) -> RunCurve:
    """Read ``eval.csv`` and ``config.yaml`` of one run directory."""
    path = Path(path)
    try:
        with (path / "eval.csv").open() as f:
            rows = list(csv.DictReader(f))
        config = yaml.safe_load((path / "config.yaml").read_text())
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"run {path} cannot be read ({err})") from None
    if not rows:
        raise ConfigError(f"run {path} has an empty eval.csv: it was stopped before its first evaluation")
    return RunCurve(
        path=path,
        config=config,
        frames=np.array([int(r["frames"]) for r in rows]),
        returns=np.array([float(r["return_mean"]) for r in rows]),
        wall_time_s=np.array([float(r["wall_time_s"]) for r in rows]),
    )


def find_runs(root: Path) -> list[Path]:
    """Every run directory under ``root`` (``root`` itself if it is one)."""
    root = Path(root)
    return sorted(p.parent for p in root.rglob("eval.csv"))


def group_runs(runs: list[RunCurve]) -> dict[str, list[RunCurve]]:
    """Runs that share every ``LABEL_KEYS`` value, keyed by that label."""
    groups: dict[str, list[RunCurve]] = defaultdict(list)
    for run in runs:
        groups[run.label].append(run)
    return dict(groups)


def smooth(values: np.ndarray, window: int = 15, order: int = 4) -> np.ndarray:
    """Savitzky-Golay smoothing (the paper: window 15, order 4); shorter series are shrunk to fit."""
    n = len(values)
    window = min(window, n if n % 2 else n - 1)
    if window <= order:
        return np.asarray(values, dtype=float)
    return savgol_filter(values, window, order)


def aggregate(runs: list[RunCurve]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(frames, mean, low, high)`` over seeds, on the evaluation points all runs share."""
    n = min(len(r.frames) for r in runs)
    frames = runs[0].frames[:n]
    stacked = np.stack([r.returns[:n] for r in runs])
    return frames, stacked.mean(0), stacked.min(0), stacked.max(0)


def plot_groups(groups: dict[str, list[RunCurve]], out: Path, title: str) -> Path:
    """One PNG: each group's smoothed mean over seeds with its smoothed min-max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for label, runs in sorted(groups.items()):
        frames, mean, low, high = aggregate(runs)
        seeds = len(runs)
        (line,) = ax.plot(frames, smooth(mean), label=f"{label} ({seeds} seed{'s' * (seeds > 1)})")
        if seeds > 1:
            ax.fill_between(frames, smooth(low), smooth(high), color=line.get_color(), alpha=0.2)
        else:
            ax.plot(frames, mean, color=line.get_color(), alpha=0.25, linewidth=0.8)
    ax.set_xlabel("environment frames")
    ax.set_ylabel("evaluation return (10 episodes)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
