"""Learning curves and tables as the paper draws them (section 4).

Each run directory holds ``eval.csv`` and its resolved ``config.yaml``; runs are grouped without
parsing directory names: by ``experiment_name`` into figures, and within a figure by every config
value that varies between its runs except the seed, into curves. A curve is the mean over seeds of
the evaluation return against frames with a min-max band, both smoothed by a Savitzky-Golay filter
(window 15, order 4).
"""
from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from scipy.signal import savgol_filter

from qtopt_torchrl.errors import ConfigError

# Keys that name a curve when they vary (a variant stands for the group choices it makes).
NAME_KEYS = ("env.name", "agent.name", "variant_name", "data.mode", "exploration.sigma_init", "batch_size",
             "training.buffer_size")
# Keys that never name a curve: what a curve averages over, and bookkeeping.
IGNORED_KEYS = ("seed", "resume", "data.offline_path", "data.dataset_path", "logging.", "checkpoint.", "device",
                "threads", "experiment_name")


@dataclass
class RunCurve:
    """One run's evaluation curve, config and (if present) final evaluation."""

    path: Path
    config: dict
    frames: np.ndarray
    returns: np.ndarray
    wall_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    final: dict | None = None

    @property
    def figure(self) -> str:
        return self.config.get("experiment_name") or "runs"

    @property
    def final_return(self) -> float:
        """The final evaluation's mean (``final_eval.json``) when present, else the last curve point."""
        return float(self.final["mean"]) if self.final else float(self.returns[-1])


def flatten(config: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        else:
            out[name] = json.dumps(value) if isinstance(value, list) else value
    return out


def load_run(path: Path) -> RunCurve:
    """Read ``eval.csv``, ``config.yaml`` and ``final_eval.json`` (if any) of one run directory."""
    path = Path(path)
    try:
        with (path / "eval.csv").open() as f:
            rows = list(csv.DictReader(f))
        config = yaml.safe_load((path / "config.yaml").read_text())
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"run {path} cannot be read ({err})") from None
    if not rows:
        raise ConfigError(f"run {path} has an empty eval.csv: it was stopped before its first evaluation")
    final_path = path / "final_eval.json"
    return RunCurve(
        path=path,
        config=config,
        frames=np.array([int(r["frames"]) for r in rows]),
        returns=np.array([float(r["return_mean"]) for r in rows]),
        wall_time_s=np.array([float(r["wall_time_s"]) for r in rows]),
        final=json.loads(final_path.read_text()) if final_path.is_file() else None,
    )


@dataclass
class SweepScan:
    """What a sweep directory holds: loadable runs, and jobs without results (failed or unfinished)."""

    runs: list[RunCurve]
    failed: list[tuple[Path, str]]
    missing: list[Path]


def scan(root: Path) -> SweepScan:
    """Every run under ``root`` (``root`` itself if it is one), and the jobs that produced nothing."""
    root = Path(root)
    if not root.exists():
        raise ConfigError(f"{root} does not exist")
    runs = [load_run(p.parent) for p in sorted(root.rglob("eval.csv"))]
    done = {r.path for r in runs}
    failed = [(p.parent, p.read_text().splitlines()[0]) for p in sorted(root.rglob("FAILED.txt"))]
    jobs = {p.parent.parent for p in root.rglob(".hydra/config.yaml")}
    missing = sorted(j for j in jobs if j not in done and j not in {f for f, _ in failed})
    if not runs:
        raise ConfigError(
            f"no finished run (a directory with eval.csv) under {root}"
            + (f"; {len(failed)} failed and {len(missing)} produced nothing" if failed or missing else "")
        )
    return SweepScan(runs, failed, missing)


def group_runs(runs: list[RunCurve]) -> dict[str, dict[str, list[RunCurve]]]:
    """``{figure: {curve label: runs}}``: curves differ in every varying config value but the seed."""
    figures: dict[str, list[RunCurve]] = defaultdict(list)
    for run in runs:
        figures[run.figure].append(run)
    grouped = {}
    for figure, members in figures.items():
        flat = [flatten(r.config) for r in members]
        keys = sorted({k for f in flat for k in f})
        # A key some runs lack (an option added after they ran) varies only if the runs that have it differ.
        varying = [
            k for k in keys
            if not _ignored(k) and len({json.dumps(f[k], default=str) for f in flat if k in f}) > 1
        ]
        signatures: dict[str, list[RunCurve]] = defaultdict(list)
        flats: dict[str, dict] = {}
        for run, f in zip(members, flat):
            signature = _label(f, varying)
            signatures[signature].append(run)
            flats[signature] = f
        # Name each curve by the fewest name-like keys (variant, agent, data mode, ...) that tell the
        # curves apart; fall back to every varying key when they do not.
        def distinct(keys: list[str]) -> bool:
            return bool(keys) and len({_label(f, keys) for f in flats.values()}) == len(flats)

        chosen: list[str] = []
        for key in (k for k in NAME_KEYS if k in varying):
            chosen.append(key)
            if distinct(chosen):
                break
        unique = distinct(chosen)
        grouped[figure] = {(_label(flats[sig], chosen) if unique else sig): runs for sig, runs in signatures.items()}
    return grouped


def _ignored(key: str) -> bool:
    return any(key.startswith(i) if i.endswith(".") else key == i for i in IGNORED_KEYS)


def _label(flat: dict, varying: list[str]) -> str:
    parts = []
    for key in varying:
        if key == "total_frames":
            continue
        value = flat.get(key)
        parts.append(str(value) if key in ("variant_name", "agent.name", "data.mode", "env.name") else f"{key}={value}")
    return " ".join(parts) or f"{flat.get('agent.name', 'run')} {flat.get('variant_name', '')}".strip()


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


def budget_note(runs: list[RunCurve]) -> str:
    """``300k frames`` or, for a scaled-down figure, ``frames_scale=0.1: 30k frames``."""
    frames = max(int(r.config.get("total_frames", 0)) for r in runs)
    scales = {float(r.config.get("frames_scale", 1.0)) for r in runs}
    text = f"{frames / 1000:g}k frames"
    if scales != {1.0}:
        text = f"frames_scale={'/'.join(f'{s:g}' for s in sorted(scales))}: {text} (reduced budget)"
    return text


def _mode(runs: list[RunCurve]) -> str:
    return str(runs[0].config.get("data", {}).get("mode", "online"))


def plot_figure(curves: dict[str, list[RunCurve]], out: Path, title: str) -> Path:
    """One PNG: each curve's smoothed mean over seeds with its smoothed min-max band. A figure whose
    curves come in several data modes with more than one curve each (the paper's Fig. 5: on-policy
    above, mixed below) gets one panel per mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    everything = [r for runs in curves.values() for r in runs]
    modes = sorted({_mode(runs) for runs in curves.values()}, key=lambda m: (m != "online", m))
    per_mode = {m: {k: v for k, v in curves.items() if _mode(v) == m} for m in modes}
    panels = list(per_mode.items()) if len(modes) > 1 and min(map(len, per_mode.values())) > 1 else [(None, curves)]
    def base(label: str) -> str:  # the curve's name without its data mode: one colour across panels
        return " ".join(w for w in label.split() if w not in modes)

    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colours = {b: palette[i % len(palette)] for i, b in enumerate(sorted({base(k) for k in curves}))}
    fig, axes = plt.subplots(len(panels), 1, figsize=(7.5, 4.5 if len(panels) == 1 else 3.4 * len(panels)),
                             dpi=120, sharex=True, sharey=True, squeeze=False)
    for ax, (mode, members) in zip(axes[:, 0], panels):
        for label, runs in sorted(members.items()):
            frames, mean, low, high = aggregate(runs)
            seeds = len(runs)
            (line,) = ax.plot(frames, smooth(mean), label=f"{label} ({seeds} seed{'s' * (seeds > 1)})",
                              color=colours[base(label)])
            if seeds > 1:
                ax.fill_between(frames, smooth(low), smooth(high), color=line.get_color(), alpha=0.2)
            ax.plot(frames, mean, color=line.get_color(), alpha=0.25, linewidth=0.7)
        ax.set_ylabel("evaluation return" if mode is None else f"evaluation return ({mode})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("environment frames")
    env_names = sorted({str(r.config.get("env", {}).get("id")) for r in everything})
    axes[0, 0].set_title(f"{title}\n{', '.join(env_names)}, {budget_note(everything)}", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def frames_to_threshold(frames: np.ndarray, mean: np.ndarray, threshold: float | None) -> int | None:
    """First frame at which the smoothed mean curve reaches ``threshold`` (None if never)."""
    if threshold is None:
        return None
    hits = np.nonzero(smooth(mean) >= threshold)[0]
    return int(frames[hits[0]]) if len(hits) else None


def table(curves: dict[str, list[RunCurve]], threshold: float | None) -> str:
    """A markdown table: final return (mean, [min, max] over seeds), area under the curve (the mean
    return over training), frames to reach ``threshold``."""
    lines = [
        f"| curve | seeds | final return | AUC (mean return) | frames to {threshold if threshold is not None else '-'} |",
        "| --- | --- | --- | --- | --- |",
    ]
    for label, runs in sorted(curves.items()):
        frames, mean, _, _ = aggregate(runs)
        finals = np.array([r.final_return for r in runs])
        span = frames[-1] - frames[0]
        auc = float(np.trapezoid(mean, frames) / span) if span > 0 else float(mean[-1])
        hit = frames_to_threshold(frames, mean, threshold)
        source = "final_eval" if all(r.final for r in runs) else "last eval"
        lines.append(
            f"| {label} | {len(runs)} | {finals.mean():.2f} [{finals.min():.2f}, {finals.max():.2f}] ({source}) "
            f"| {auc:.2f} | {hit if hit is not None else 'not reached'} |"
        )
    return "\n".join(lines)


def default_threshold(runs: list[RunCurve]) -> float | None:
    """The env's "solved" threshold when every run is on the same env that defines one."""
    from qtopt_torchrl.envs import check_env_id

    ids = {r.config.get("env", {}).get("id") for r in runs}
    if len(ids) != 1:
        return None
    value = check_env_id(ids.pop()).reward_threshold
    return None if value is None or math.isinf(value) else float(value)
