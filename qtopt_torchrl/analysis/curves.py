"""Learning curves and tables as the paper draws them (section 4).

Each run directory holds ``eval.csv`` and its resolved ``config.yaml``; runs are grouped without
parsing directory names: by ``experiment_name``, env and frame budget into figures (one env per figure:
two envs never share an axis), and within a figure by every config value that varies between its runs
except the seed, into curves. A curve is the mean over seeds of an evaluation metric (the episode
return, or the paper's "averaged reward value per step") against frames, with a min-max band, both
smoothed by a Savitzky-Golay filter (window 15, order 4). Seeds are aggregated by frame: each run's
curve is interpolated onto common frames, so runs that evaluated at slightly different frames (an
evaluation runs within ``num_envs`` frames of each multiple of ``eval.interval_frames``) line up.
"""
from __future__ import annotations

import csv
import json
import math
import re
import textwrap
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml
from scipy.signal import savgol_filter

from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.machine import run_code, run_numerics

# Keys that name a curve when they vary (a variant stands for the group choices it makes).
NAME_KEYS = ("variant_name", "agent.name", "data.mode", "distributed.name", "exploration.sigma_init", "batch_size",
             "training.buffer_size")
# Keys that never name a curve: what a curve averages over, what a figure is split by, and bookkeeping.
IGNORED_KEYS = ("seed", "resume", "data.offline_path", "data.dataset_path", "logging.", "checkpoint.", "device",
                "threads", "experiment_name", "env.", "total_frames", "frames_scale")
# Values shown bare in a legend (their key is obvious from the value).
BARE_KEYS = ("variant_name", "agent.name", "data.mode", "distributed.name")
# Bare values a reader would not recognise, as the legend words them.
BARE_WORDS = {("distributed.name", "none"): "one process"}

METRICS = {
    # metric: (eval.csv column, y-axis label)
    "return": ("return_mean", "evaluation return"),
    "reward_per_step": ("reward_per_step", "reward per step (evaluation)"),
}
SMOOTHING = (15, 4)  # Savitzky-Golay window and order (the paper's)


@dataclass
class RunCurve:
    """One run's evaluation curve, config and (if present) final evaluation."""

    path: Path
    config: dict
    frames: np.ndarray
    returns: np.ndarray
    wall_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    final: dict | None = None
    reward_per_step: np.ndarray = field(default_factory=lambda: np.zeros(0))
    updates: np.ndarray = field(default_factory=lambda: np.zeros(0))
    return_std: np.ndarray = field(default_factory=lambda: np.zeros(0))  # each evaluation's std over its episodes
    episode_length: np.ndarray = field(default_factory=lambda: np.zeros(0))  # each evaluation's mean episode length
    cut: bool = False  # cut short of its budget (``cut_at``): finished there
    numerics: str | None = None  # the CEM's scoring precision it ran with (``machine.json``; None: not recorded)
    commits: tuple[str, ...] = ()  # the code's git commit(s) it ran (``machine.json``; (): not recorded)
    tree_clean: bool | None = None  # whether they were clean checkouts (None: not recorded)

    @property
    def figure(self) -> str:
        return self.config.get("experiment_name") or "runs"

    @property
    def env_name(self) -> str:
        env = self.config.get("env", {})
        return str(env.get("name") or env.get("id") or "env")

    @property
    def budget(self) -> int:
        return int(self.config.get("total_frames", 0) or 0)

    @property
    def finished(self) -> bool:
        """It wrote its final evaluation, or (``eval.final_episodes=0``) evaluated at its frame budget."""
        return self.cut or self.final is not None or (len(self.frames) > 0 and self.frames[-1] >= self.budget > 0)

    def metric(self, name: str) -> np.ndarray:
        """The curve of ``name`` (``return`` or ``reward_per_step``) at ``self.frames``."""
        check_metric(name)
        return self.returns if name == "return" else self.reward_per_step

    def final_value(self, name: str = "return") -> float:
        """The final evaluation's value of ``name`` (``final_eval.json``) when present, else the last
        curve point; reward per step is the final mean return over the mean episode length."""
        if not self.final:
            return float(self.metric(name)[-1])
        if name == "return":
            return float(self.final["mean"])
        return float(self.final["mean"]) / float(self.final["mean_episode_length"])

    @property
    def final_return(self) -> float:
        return self.final_value("return")


def check_metric(name: str) -> None:
    if name not in METRICS:
        raise ConfigError(f"--metric={name!r} is not one of {', '.join(METRICS)}")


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
        reward_per_step=np.array([float(r.get("reward_per_step") or "nan") for r in rows]),
        updates=np.array([int(r.get("updates") or 0) for r in rows]),
        return_std=np.array([float(r.get("return_std") or "nan") for r in rows]),
        episode_length=np.array([float(r.get("episode_length") or "nan") for r in rows]),
        numerics=run_numerics(path),
        **dict(zip(("commits", "tree_clean"), run_code(path))),
    )


def cut_at(run: RunCurve, frames: int) -> RunCurve:
    """``run`` as if it had been trained for ``frames`` (``--frames``, to compare runs of different budgets,
    e.g. Fig. 3's 200k-frame noisy runs with Fig. 5's 300k-frame vanilla ones): its evaluations up to
    ``frames``, and no final evaluation (``final_eval.json`` judged its policy at its own budget), so its
    "final" is its curve's last value there. A run whose budget is at most ``frames`` is returned whole; an
    unfinished one that stopped before ``frames`` stays unfinished."""
    if run.budget <= frames:
        return run
    keep = run.frames <= frames
    if not keep.any():
        raise ConfigError(f"--frames={frames}: run {run.path} has no evaluation at or before frame {frames}")
    reached = run.finished or run.frames[-1] >= frames  # (an unfinished run that stopped short of it stays unfinished)
    return replace(
        run, config={**run.config, "total_frames": int(frames)}, final=None, cut=reached,
        **{name: getattr(run, name)[keep] for name in ("frames", "returns", "wall_time_s", "reward_per_step", "updates",
                                                  "return_std", "episode_length")
           if len(getattr(run, name)) == len(keep)},
    )


@dataclass
class SweepScan:
    """What a directory of runs holds: finished runs; unfinished ones (an ``eval.csv`` that stops short
    of the budget, no ``final_eval.json``: still running, or stopped); and jobs without results."""

    runs: list[RunCurve]
    failed: list[tuple[Path, str]]
    missing: list[Path]
    unfinished: list[RunCurve] = field(default_factory=list)


def scan(root: Path) -> SweepScan:
    """Every run under ``root`` (``root`` itself if it is one), and the jobs that produced nothing."""
    root = Path(root)
    if not root.exists():
        raise ConfigError(f"{root} does not exist")
    from qtopt_torchrl.sweeps import ASIDE, failed_jobs

    failed = failed_jobs(root)  # (a failure a rerun has since set aside, or a job finished since, is no failure)
    failed_dirs = {f for f, _ in failed}
    loaded = [load_run(p.parent) for p in sorted(root.rglob("eval.csv"))
              if p.parent not in failed_dirs and ASIDE not in p.relative_to(root).parts[:-1]]
    runs = [r for r in loaded if r.finished]
    unfinished = [r for r in loaded if not r.finished]
    done = {r.path for r in loaded}
    jobs = {p.parent.parent for p in root.rglob(".hydra/config.yaml")}
    missing = sorted(j for j in jobs if j not in done and j not in failed_dirs)
    if not runs and not unfinished:
        raise ConfigError(
            f"no run (a directory with eval.csv) under {root}"
            + (f"; {len(failed)} failed and {len(missing)} produced nothing" if failed or missing else "")
        )
    return SweepScan(runs, failed, missing, unfinished)


UNFINISHED = " (unfinished)"


def group_runs(
    runs: list[RunCurve], duplicates: list[tuple[RunCurve, RunCurve]] | None = None
) -> dict[str, dict[str, list[RunCurve]]]:
    """``{figure: {curve label: runs}}``.

    A figure is one experiment on one env at one frame budget (the key adds the env and the budget
    only where the experiment's runs have several). Curves differ in every varying config value but
    the seed; unfinished runs form curves of their own (label ending "(unfinished)"), never averaged
    with finished ones. Within a curve each seed counts once: of two runs with the same seed the newer
    (its ``eval.csv`` written last; then the one with more evaluations) is kept, and the pair ``(kept, dropped)`` is appended to
    ``duplicates``.
    """
    by_figure: dict[str, list[RunCurve]] = defaultdict(list)
    for run in runs:
        by_figure[run.figure].append(run)
    figures: dict[str, list[RunCurve]] = {}
    for figure, members in by_figure.items():
        envs = {r.env_name for r in members}
        budgets = {r.budget for r in members}
        for run in members:
            parts = ([run.env_name] if len(envs) > 1 else []) + ([frames_text(run.budget)] if len(budgets) > 1 else [])
            figures.setdefault(f"{figure} [{', '.join(parts)}]" if parts else figure, []).append(run)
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
            signature = json.dumps([f.get(k) for k in varying], default=str) + ("" if run.finished else UNFINISHED)
            signatures[signature].append(run)
            flats[signature] = f
        chosen = legend_keys(list(flats.values()), varying)
        curves = {}
        for sig, curve_runs in signatures.items():
            label = _label(flats[sig], chosen) + (UNFINISHED if sig.endswith(UNFINISHED) else "")
            curves[label] = _one_run_per_seed(curve_runs, duplicates)
        grouped[figure] = curves
    return grouped


def legend_keys(flats: list[dict], varying: list[str]) -> list[str]:
    """The fewest varying keys that tell the curves apart: name-like keys first (variant, agent, data
    mode, ...), then any other key that separates more curves; never a key all curves share."""

    def count(keys: list[str]) -> int:
        return len({tuple(json.dumps(f.get(k), default=str) for k in keys) for f in flats})

    target = count(varying)
    chosen: list[str] = []
    for key in [k for k in NAME_KEYS if k in varying] + [k for k in varying if k not in NAME_KEYS]:
        if count(chosen) >= target:
            break
        if count(chosen + [key]) > count(chosen):
            chosen.append(key)
    return chosen


def _one_run_per_seed(runs: list[RunCurve], duplicates: list | None) -> list[RunCurve]:
    by_seed: dict[object, list[RunCurve]] = defaultdict(list)
    for run in runs:
        by_seed[run.config.get("seed")].append(run)
    kept = []
    for seed, same in by_seed.items():
        same.sort(key=lambda r: (_mtime(r), len(r.frames)), reverse=True)  # a rerun replaces the older run
        kept.append(same[0])
        if duplicates is not None:
            duplicates.extend((same[0], other) for other in same[1:])
    return sorted(kept, key=lambda r: str(r.config.get("seed")))


def _mtime(run: RunCurve) -> float:
    try:
        return (run.path / "eval.csv").stat().st_mtime
    except OSError:
        return 0.0


def _ignored(key: str) -> bool:
    return any(key.startswith(i) if i.endswith(".") else key == i for i in IGNORED_KEYS)


def _label(flat: dict, keys: list[str]) -> str:
    parts = []
    for key in keys:
        value = flat.get(key)
        if value is None and key not in BARE_KEYS:  # unset here (no noisy layer has a sigma): the rest names it
            continue
        if key in BARE_KEYS:
            parts.append(BARE_WORDS.get((key, value), str(value)))
        else:
            parts.append(f"{key.rsplit('.', 1)[-1]}={value}")
    # one curve alone: name it by what it is (agent and variant)
    return " ".join(parts) or " ".join(str(flat[k]) for k in ("agent.name", "variant_name") if flat.get(k)) or "run"


def smooth(values: np.ndarray, window: int = SMOOTHING[0], order: int = SMOOTHING[1]) -> np.ndarray:
    """Savitzky-Golay smoothing (the paper: window 15, order 4) along the last axis (one curve, or one a row);
    shorter series are shrunk to fit."""
    n = np.shape(values)[-1]
    window = min(window, n if n % 2 else n - 1)
    if window <= order:
        return np.asarray(values, dtype=float)
    return savgol_filter(values, window, order, axis=-1)


def aggregate(runs: list[RunCurve], metric: str = "return") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(frames, mean, low, high)`` of ``metric`` over seeds, by frame.

    The common frames are those of the run with the most evaluations, within the span every run covers
    (from the latest first evaluation to the earliest last one); each run is linearly interpolated
    onto them, so seeds are compared at the same frame even where their evaluations fell a few frames
    apart or one of them skipped one.
    """
    lo = max(r.frames[0] for r in runs)
    hi = min(r.frames[-1] for r in runs)
    reference = max(runs, key=lambda r: int(((r.frames >= lo) & (r.frames <= hi)).sum()))
    frames = reference.frames[(reference.frames >= lo) & (reference.frames <= hi)]
    stacked = np.stack([np.interp(frames, r.frames, r.metric(metric)) for r in runs])
    return frames, stacked.mean(0), stacked.min(0), stacked.max(0)


def seed_aucs(runs: list[RunCurve], metric: str = "return") -> list[float]:
    """Each seed's area under its curve of ``metric`` per frame (the mean over training: the paper's "learning
    efficiency"), over the frames every seed of the curve covers (``aggregate``'s)."""
    from qtopt_torchrl.sweeps import area_per_frame  # (as curves' other use of sweeps: deferred, Hydra's import)

    frames = aggregate(runs, metric)[0]
    return [area_per_frame(frames, np.interp(frames, run.frames, run.metric(metric))) for run in runs]


def frames_text(frames: int) -> str:
    """``30k``, ``839.68k``, ``1M``: a frame budget for titles and file names."""
    if frames >= 1_000_000 and frames % 100_000 == 0:
        return f"{frames / 1e6:g}M"
    return f"{frames / 1000:g}k"


def budget_note(runs: list[RunCurve]) -> str:
    """``300k frames`` or, for a scaled-down figure, ``frames_scale=0.1: 30k frames (reduced budget)``."""
    frames = max(r.budget for r in runs)
    scales = {float(r.config.get("frames_scale", 1.0)) for r in runs}
    text = f"{frames_text(frames)} frames"
    if scales != {1.0}:
        text = f"frames_scale={'/'.join(f'{s:g}' for s in sorted(scales))}: {text} (reduced budget)"
    return text


def reduced_budget_caveat(runs: list[RunCurve]) -> str | None:
    """The warning a table or plot of a scaled-down figure carries, or None at the paper's budget."""
    scales = {float(r.config.get("frames_scale", 1.0)) for r in runs}
    if scales == {1.0}:
        return None
    frames = frames_text(max(r.budget for r in runs))
    return (f"Reduced budget (frames_scale={'/'.join(f'{s:g}' for s in sorted(scales))}, {frames} frames): not the "
            f"paper's; compare with the paper's figures only up to these frames.")


def figure_title(figure: str) -> str:
    """The figure's title: ``Fig. 5: PAL, PER and vanilla QT-Opt`` from the header of
    ``conf/experiment/<figure>.yaml`` (its first line "Figure N of the paper: <what> on <env>"), else
    the name itself."""
    name = figure.split(" [")[0]
    path = Path(__file__).resolve().parents[2] / "conf" / "experiment" / f"{name}.yaml"
    if not path.is_file():
        return figure
    header = []
    for line in path.read_text().splitlines():
        if line.startswith("# @package"):
            continue
        if not line.startswith("#"):
            break
        header.append(line.lstrip("# ").strip())
    match = re.match(r"Figure (\d+)(?: \(([^)]*)\))? of the paper: (.*)", " ".join(header))
    if not match:
        return figure
    number, part, what = match.groups()
    what = re.split(r"\.\s| on (?=[A-Z]|the )", what, maxsplit=1)[0].strip(" ,.")
    what = what[0].upper() + what[1:]
    return f"Fig. {number}{f' ({part})' if part else ''}: {what}"  # (the env and budget: the title's 2nd line)


def figure_filename(figure: str, runs: list[RunCurve], metric: str = "return") -> str:
    """``fig5_pal_reacher_s0.1_30k.png``: the figure, env, scale and budget (two scales or envs never
    overwrite each other), and the metric when it is not the return."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", figure.split(" [")[0]).strip("_") or "runs"
    envs = sorted({r.env_name for r in runs})
    scales = sorted({float(r.config.get("frames_scale", 1.0)) for r in runs})
    budget = frames_text(max(r.budget for r in runs))
    words = name.split("_")
    parts = [name] + ([] if "-".join(envs) in words else ["-".join(envs)])  # (issue3_reacher_30k says it already)
    if scales != [1.0]:
        parts.append("s" + "-".join(f"{s:g}" for s in scales))
    parts += [] if budget in words else [budget]
    if metric != "return":
        parts.append(metric)
    return "_".join(parts) + ".png"


def caption(curves: dict[str, list[RunCurve]]) -> str:
    """``Mean over 3 seeds, min-max band, Savitzky-Golay (15, 4) ...``: what a plot averages and how."""
    seeds = sorted({len(runs) for runs in curves.values()})
    if seeds[-1] == 1:
        what = "One seed per curve (no band)"
    else:
        count = f"{seeds[0]}" if len(seeds) == 1 else f"{seeds[0]}-{seeds[-1]} (see the legend)"
        what = f"Mean over {count} seeds, min-max band"
    interval = {r.config.get("eval", {}).get("interval_frames") for runs in curves.values() for r in runs}
    episodes = {r.config.get("eval", {}).get("episodes") for runs in curves.values() for r in runs}
    protocol = ""
    if len(interval) == 1 and len(episodes) == 1 and None not in interval | episodes:
        protocol = f"; each point {episodes.pop()} deterministic episodes, every {interval.pop()} frames"
    return (f"{what}, Savitzky-Golay {SMOOTHING} (thin lines: unsmoothed){protocol}.")


def _mode(runs: list[RunCurve]) -> str:
    return str(runs[0].config.get("data", {}).get("mode", "online"))


def _wrap(label: str, width: int = 32) -> str:
    return "\n".join(textwrap.wrap(label, width, break_on_hyphens=False)) or label


def plot_figure(curves: dict[str, list[RunCurve]], out: Path, title: str, metric: str = "return",
                root: str | None = None) -> Path:
    """One PNG: each curve's smoothed mean over seeds with its smoothed min-max band (the curve's colour
    at a lower alpha, shown with the line in the legend), the metric on the y-axis, the title and a
    caption saying what is averaged and how it is smoothed. A figure whose curves come in several data
    modes with more than one curve each (the paper's Fig. 5: on-policy above, mixed below) gets one
    panel per mode. All runs must be on one env (``group_runs`` splits figures by env).

    Args:
        curves: ``{label: runs}`` of one figure (``group_runs``).
        out: the PNG to write.
        title: the figure's name (an experiment's is expanded by ``figure_title``).
        metric: ``return`` or ``reward_per_step``.
        root: the directory the runs came from, named in the title of runs without an experiment.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.legend_handler import HandlerTuple
    from matplotlib.patches import Patch

    check_metric(metric)
    everything = [r for runs in curves.values() for r in runs]
    env_ids = sorted({str(r.config.get("env", {}).get("id")) for r in everything})
    if len(env_ids) > 1:
        raise ConfigError(f"one plot per env: these curves are on {', '.join(env_ids)} (group them with group_runs)")
    modes = sorted({_mode(runs) for runs in curves.values()}, key=lambda m: (m != "online", m))
    per_mode = {m: {k: v for k, v in curves.items() if _mode(v) == m} for m in modes}
    panels = list(per_mode.items()) if len(modes) > 1 and min(map(len, per_mode.values())) > 1 else [(None, curves)]

    def base(label: str) -> str:  # the curve's name without its data mode: one colour across panels
        return " ".join(w for w in label.split() if w not in modes) if panels[0][0] is not None else label

    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colours = {b: palette[i % len(palette)] for i, b in enumerate(sorted({base(k) for k in curves}, key=curve_order))}
    fig, axes = plt.subplots(len(panels), 1, figsize=(8.5, 4.8 if len(panels) == 1 else 3.6 * len(panels)),
                             dpi=120, sharex=True, sharey=True, squeeze=False)
    for ax, (mode, members) in zip(axes[:, 0], panels):
        handles, labels = [], []
        for label, runs in sorted(members.items(), key=lambda item: curve_order(item[0])):
            frames, mean, low, high = aggregate(runs, metric)
            seeds = len(runs)
            colour = colours[base(label)]
            shown = base(label) if mode is not None else label
            dashes = (4, 2) if label.endswith(UNFINISHED) else (None, None)
            (line,) = ax.plot(frames, smooth(mean), color=colour, dashes=dashes)
            handle = line
            if seeds > 1:
                ax.fill_between(frames, smooth(low), smooth(high), color=colour, alpha=0.15, linewidth=0)
                handle = (Patch(facecolor=colour, alpha=0.15), line)
            ax.plot(frames, mean, color=colour, alpha=0.3, linewidth=0.6)
            handles.append(handle)
            labels.append(_wrap(f"{shown} ({seeds} seed{'s' * (seeds > 1)})"))
        ylabel = METRICS[metric][1]
        ax.set_ylabel(ylabel if mode is None else f"{ylabel} ({mode})")
        ax.grid(alpha=0.3)
        ax.legend(handles, labels, handler_map={tuple: HandlerTuple(ndivide=1)}, fontsize=7,
                  loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    axes[-1, 0].set_xlabel("environment frames")
    name = title.split(" [")[0]
    heading = figure_title(name) if name != "runs" else f"Runs under {root or 'this directory'}"
    axes[0, 0].set_title(f"{heading}\n{env_ids[0]}, {budget_note(everything)}", fontsize=10)
    text = caption(curves)
    caveat = reduced_budget_caveat(everything)
    if caveat:
        text += " Reduced budget: not the paper's; compare with its figures only up to these frames."
    fig.text(0.01, 0.01, _wrap(text, 130), fontsize=7, va="bottom")
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def curve_order(label: str) -> tuple:
    """Sort key of a curve label in natural order: the numbers in it compare as numbers, so a swept size lists
    ``buffer_size=256`` before ``buffer_size=1024`` and a noise ``sigma=0.005`` before ``sigma=0.05``."""
    return tuple((0, float(part), "") if re.fullmatch(r"\d+(\.\d+)?(e-?\d+)?", part) else (1, 0.0, part)
                 for part in re.split(r"(\d+(?:\.\d+)?(?:e-?\d+)?)", label) if part)


def frames_to_threshold(frames: np.ndarray, mean: np.ndarray, threshold: float | None) -> int | None:
    """First frame at which the smoothed mean curve reaches ``threshold`` (None if never)."""
    if threshold is None:
        return None
    hits = np.nonzero(smooth(mean) >= threshold)[0]
    return int(frames[hits[0]]) if len(hits) else None


def table(curves: dict[str, list[RunCurve]], threshold: float | None, metric: str = "return") -> str:
    """A markdown table: the final value of ``metric`` and the area under the curve (its mean over training),
    each as mean [min, max] over seeds, frames to reach ``threshold`` (returns only); a scaled-down
    figure's table ends with the reduced-budget caveat."""
    check_metric(metric)
    name = "return" if metric == "return" else "reward per step"
    if metric != "return":
        threshold = None
    lines = [
        f"| curve | seeds | final {name} | AUC (mean {name}) | frames to {threshold if threshold is not None else '-'} "
        "| wall time per run | updates/s |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, runs in sorted(curves.items(), key=lambda item: curve_order(item[0])):
        frames, mean, _, _ = aggregate(runs, metric)
        finals = np.array([r.final_value(metric) for r in runs])
        aucs = np.array(seed_aucs(runs, metric))  # (their mean is the mean curve's area)
        hit = frames_to_threshold(frames, mean, threshold)
        source = "final_eval" if all(r.final for r in runs) else "last eval"
        digits = 2 if metric == "return" else 4
        lines.append(
            f"| {label} | {len(runs)} | {finals.mean():.{digits}f} [{finals.min():.{digits}f}, "
            f"{finals.max():.{digits}f}] ({source}) | {aucs.mean():.{digits}f} [{aucs.min():.{digits}f}, "
            f"{aucs.max():.{digits}f}] | {hit if hit is not None else 'not reached'} "
            f"| {wall_text(runs)} |"
        )
    members = [r for runs in curves.values() for r in runs]
    for note in (reduced_budget_caveat(members), numerics_caveat(curves), provenance_caveat(curves)):
        if note:
            lines.append(f"\n{note}")
    return "\n".join(lines)


def numerics_caveat(curves: dict[str, list[RunCurve]]) -> str | None:
    """The warning a table carries when its runs did not all run with the same numerics (``machine.json``): which
    curves ran with which, so that a difference between curves is not read as the variants' alone."""
    seen: dict[str, list[str]] = {}
    for label, runs in sorted(curves.items(), key=lambda item: curve_order(item[0])):
        for run in runs:
            names = seen.setdefault(run.numerics or "not recorded (machine.json missing)", [])
            seed = f"{label} seed {run.config.get('seed')}" if len(runs) > 1 else label
            names.append(seed)
    if len(seen) < 2:
        return None
    parts = "; ".join(f"{numerics}: {', '.join(names)}" for numerics, names in seen.items())
    return (f"Mixed numerics: these runs scored the CEM on machines of different precision ({parts}); the same "
            f"seed and config give other numbers in the other, so a gap between curves is not the variants' alone.")


def provenance_caveat(curves: dict[str, list[RunCurve]]) -> str | None:
    """The warning a table carries where a matching config does not prove matching code (``machine.json``'s commit):
    runs that record no commit or no clean-tree flag, runs made from a tree with uncommitted changes, and curves
    whose seeds ran different commits (a difference between seeds could be the code's)."""
    lacking, dirty, mixed = [], [], []
    members = 0
    for label, runs in sorted(curves.items(), key=lambda item: curve_order(item[0])):
        for run in runs:
            members += 1
            name = f"{label} seed {run.config.get('seed')}" if len(runs) > 1 else label
            if not run.commits or run.tree_clean is None:
                lacking.append(name)
            elif not run.tree_clean:
                dirty.append(name)
        commits = {c for run in runs for c in run.commits}
        if len(commits) > 1:
            mixed.append(f"{label} ({', '.join(sorted(c[:10] for c in commits))})")
    notes = []
    if lacking:
        what = (f"none of these {members} runs records its code commit and whether its tree was clean (machine.json"
                if len(lacking) == members else f"{', '.join(lacking)}: no code commit or clean-tree flag (machine.json")
        notes.append(f"{what}; made before they were recorded, or outside a git checkout), so a matching config does "
                     f"not prove matching code")
    if dirty:
        notes.append(f"{', '.join(dirty)}: made from a checkout with uncommitted changes (the commit does not hold "
                     f"all of its code)")
    if mixed:
        notes.append(f"different commits inside one curve: {'; '.join(mixed)}")
    return f"Provenance: {'; '.join(notes)}." if notes else None


def wall_text(runs: list[RunCurve]) -> str:
    """``12.3 min [10.1, 15.0] | 85.2``: each run's wall time at its last evaluation (acting, updates and
    evaluations; a resumed run's includes its earlier sessions), and updates per second of wall time over the runs."""
    walls = np.array([r.wall_time_s[-1] if len(r.wall_time_s) else np.nan for r in runs]) / 60
    updates = sum(int(r.updates[-1]) if len(r.updates) else 0 for r in runs)
    rate = updates / (walls.sum() * 60) if np.nansum(walls) > 0 else float("nan")
    return f"{walls.mean():.1f} min [{walls.min():.1f}, {walls.max():.1f}] | {rate:.1f}"


def default_threshold(runs: list[RunCurve]) -> float | None:
    """The env's "solved" threshold when every run is on the same env that defines one."""
    from qtopt_torchrl.envs import check_env_id

    ids = {r.config.get("env", {}).get("id") for r in runs}
    if len(ids) != 1:
        return None
    value = check_env_id(ids.pop()).reward_threshold
    return None if value is None or math.isinf(value) else float(value)
