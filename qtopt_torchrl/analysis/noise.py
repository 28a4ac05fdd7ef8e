"""Each run's own evaluation noise, drawn again: whether a verdict's decision stands above it.

A seed's value on a claim's measure (its final return, its AUC, the frame its smoothed curve first reaches V, ...)
is read off evaluations that are noisy themselves: the final is a mean over 100 episodes (``final_eval.json``'s
``stderr``, about 1 on Reacher), each curve point a mean over ``eval.episodes`` (10: a standard error of about 3 on
Reacher). Two curves whose seeds part by less than that could part the other way were the same trained agents
evaluated again, so a decision of ``verdicts.judge`` must also stand when each run's evaluations are drawn again
from their own noise:

- each evaluation point of a run is redrawn as ``mean + std / sqrt(episodes) * z`` (``eval.csv``'s ``return_mean``
  and ``return_std``, the run's ``eval.episodes``), its final as ``mean + stderr * z`` (``final_eval.json``; a run
  without one, or cut short by ``--frames``, takes its last curve point's), every z an independent standard normal
  (reward per step: the return's noise over the evaluation's mean episode length);
- each seed's value is computed again from the redrawn evaluations, by the measure's own rule (smoothing and all:
  ``verdicts.Measure.redrawn``);
- the decision stands in a redraw when the redrawn values' one-sided Mann-Whitney p-value in its direction is still
  at most the level (``statistics.mann_whitney_p_rows``).

A decision is kept where it stands in at least ``STANDS`` of ``NOISE_DRAWS`` redraws (from ``NOISE_SEED``: a verdict
prints the same every time). With three seeds a side, where the only decision is a complete separation, that asks
about as much as a gap between the two nearest seeds of 1.645 times their combined evaluation standard error (the
one-sided 95% point). A missing ``return_std`` (an ``eval.csv`` older than the column) counts as no noise.
"""
from __future__ import annotations

import numpy as np

from qtopt_torchrl.analysis.curves import RunCurve, check_metric, smooth

NOISE_DRAWS = 2000  # redraws of every run's evaluations a decision is tested on
NOISE_SEED = 0
STANDS = 0.95  # the share of redraws a decision must stand in


def point_noise(run: RunCurve, metric: str = "return") -> np.ndarray:
    """The standard error of each evaluation point of ``metric``: its episodes' std over the square root of their
    number (``eval.episodes``, 10 unless the run's config says otherwise), ``[K]``."""
    check_metric(metric)
    episodes = float((run.config.get("eval") or {}).get("episodes") or 10)
    std = run.return_std if len(run.return_std) == len(run.frames) else np.full(len(run.frames), np.nan)
    noise = np.nan_to_num(std, nan=0.0) / np.sqrt(episodes)
    if metric == "reward_per_step":
        length = run.episode_length if len(run.episode_length) == len(run.frames) else np.ones(len(run.frames))
        noise = noise / np.where(np.isfinite(length) & (length > 0), length, 1.0)
    return noise


def final_noise(run: RunCurve, metric: str = "return") -> float:
    """The standard error of the run's final value (``RunCurve.final_value``'s): ``final_eval.json``'s ``stderr``
    (over its mean episode length for reward per step), else its last curve point's."""
    if not run.final:
        return float(point_noise(run, metric)[-1])
    stderr = float(run.final.get("stderr") or 0.0)
    return stderr / float(run.final["mean_episode_length"]) if metric == "reward_per_step" else stderr


def redraw(run: RunCurve, metric: str, rng: np.random.Generator, draws: int) -> tuple[np.ndarray, np.ndarray]:
    """``draws`` redraws of the run's evaluations from their own noise: the curve of ``metric`` ``[draws, K]`` and the
    final value ``[draws]``."""
    curve = run.metric(metric)
    curves = curve[None, :] + point_noise(run, metric)[None, :] * rng.standard_normal((draws, len(curve)))
    finals = run.final_value(metric) + final_noise(run, metric) * rng.standard_normal(draws)
    return curves, finals


def interp_rows(x: np.ndarray, xp: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``np.interp(x, xp, row)`` of every row of ``rows [D, len(xp)]`` at once, for ``x`` inside ``xp``'s span:
    ``[D, len(x)]``."""
    if len(xp) == 1:
        return np.repeat(rows[:, :1], len(x), axis=1)
    left = np.clip(np.searchsorted(xp, x, side="right") - 1, 0, len(xp) - 2)
    t = (x - xp[left]) / (xp[left + 1] - xp[left])
    return rows[:, left] * (1 - t) + rows[:, left + 1] * t


def first_reach_rows(frames: np.ndarray, rows: np.ndarray, value: float) -> np.ndarray:
    """``curves.frames_to_threshold`` of every row of ``rows [D, K]`` (``inf``: never): the first frame at which the
    smoothed row reaches ``value``, ``[D]``."""
    hits = smooth(rows) >= value
    return np.where(hits.any(axis=1), frames[hits.argmax(axis=1)].astype(float), np.inf)
