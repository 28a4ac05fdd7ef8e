"""What a run records as it trains, besides its checkpoints: the learning curve's evaluations (``eval.csv``, then
``final_eval.json``) and the periodic critic probe's rows (``diagnose.csv``), each with its scalars and a line of
``run.log``. A resumed run cuts each CSV file back to its checkpoint: the rows after it will be written again.
"""
from __future__ import annotations

import csv
import io
import logging
import math
from pathlib import Path
from typing import Callable

import numpy as np

from qtopt_torchrl.checkpoint import RunState
from qtopt_torchrl.config import write_atomically
from qtopt_torchrl.evaluation import (
    EvalResult, dumps_statistics, evaluate, evaluate_episodes, final_eval_seed, solved_threshold, summarize,
)

log = logging.getLogger(__name__)

EVAL_COLUMNS = (
    "frames", "updates", "wall_time_s", "return_mean", "return_std", "reward_per_step",
    "episode_length", "train_return", "train_episodes",
)

Scalars = Callable[[dict[str, float]], None]  # logs scalars at the run's current frame (the trainer's ``_log``)


class RunTable:
    """One CSV file of the run (``eval.csv``, ``diagnose.csv``) with ``columns``, a row per record."""

    def __init__(self, path: Path, columns):
        self.path, self.columns = Path(path), columns

    def append(self, row: dict) -> None:
        """Append ``row`` (the header first, in a new file)."""
        new = not self.path.exists()
        with self.path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns)
            if new:
                writer.writeheader()
            writer.writerow(row)

    def truncate(self, last_frames: int) -> None:
        """Drop the rows written after frame ``last_frames``, the checkpoint's (they will be written again)."""
        if not self.path.exists():
            return
        with self.path.open() as f:  # (a row cut short by a kill has empty columns: it goes too)
            rows = [r for r in csv.DictReader(f) if None not in r.values() and r["frames"].isdigit()
                    and int(r["frames"]) <= last_frames]
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=self.columns)
        writer.writeheader()
        writer.writerows(rows)
        write_atomically(self.path, text.getvalue())  # a kill mid-write leaves the old file, never half of it


class Evaluations:
    """The run's evaluations of the greedy policy: the curve's (``evaluation.evaluate``: a row of ``eval.csv``,
    ``eval/*`` and ``time/*`` scalars) and the final one (``final_eval.json``).

    Args:
        cfg: the run's config (``eval.final_episodes``, ``seed``, ``env.id``).
        run_dir: where ``eval.csv`` and ``final_eval.json`` go.
        env, actor, episode_cap: the evaluation env (``evaluation.make_eval_env``), the policy, the longest episode.
        scalars: where the scalars go.
    """

    def __init__(self, cfg, run_dir: Path, env, actor, episode_cap: int, scalars: Scalars):
        self.cfg, self.run_dir, self.env, self.actor, self.episode_cap = cfg, Path(run_dir), env, actor, episode_cap
        self.scalars = scalars
        self.table = RunTable(self.run_dir / "eval.csv", EVAL_COLUMNS)

    def curve(self, state: RunState, wall_time_s: Callable[[], float]) -> EvalResult:
        """Evaluate now, at ``state.frames`` (``wall_time_s``: the run's seconds so far, read after the episodes)."""
        result = evaluate(self.env, self.actor, self.episode_cap)
        state.eval_frames = state.frames
        recent = state.train_returns[-10:]
        row = {
            "frames": state.frames,
            "updates": state.updates,
            "wall_time_s": round(wall_time_s(), 2),
            "return_mean": result.return_mean,
            "return_std": result.return_std,
            "reward_per_step": result.reward_per_step,
            "episode_length": result.episode_length,
            "train_return": float(np.mean(recent)) if recent else math.nan,
            "train_episodes": state.train_episodes,
        }
        self.table.append(row)
        self.scalars({f"eval/{k}": row[k] for k in ("return_mean", "return_std", "reward_per_step", "episode_length")})
        self.scalars({"time/wall_time_s": row["wall_time_s"], "time/updates": state.updates})
        log.info(
            "evaluation at frame %d: return %.2f +- %.2f (std), %d updates, %.0f s",
            state.frames, result.return_mean, result.return_std, state.updates, row["wall_time_s"],
        )
        return result

    def final(self, state: RunState):
        """``eval.final_episodes`` deterministic episodes at the end of the run -> ``final_eval.json`` (``None``
        where there are none)."""
        n = self.cfg.eval.final_episodes
        if not n:
            return None
        seed = final_eval_seed(self.cfg.seed)
        returns, lengths = evaluate_episodes(self.env, self.actor, self.episode_cap, n, seed)
        result = summarize(
            returns, lengths, solved_threshold(self.cfg.env.id),
            frames=state.frames, updates=state.updates, seed=seed,
        )
        (self.run_dir / "final_eval.json").write_text(dumps_statistics(result.to_dict()))
        self.scalars({"eval/final_return_mean": result.mean})
        return result

    def resumed(self, state: RunState) -> None:
        """The run resumed: ``eval.csv`` keeps the rows up to the checkpoint's last evaluation."""
        self.table.truncate(state.eval_frames)


class CriticProbe:
    """The critic diagnostic during training (``diagnosis.DiagnosisProbe``, every ``diagnose.interval_frames``): a
    row of ``diagnose.csv``, ``diagnose/*`` scalars and a line of ``run.log`` each time.

    Args:
        probe: the probe ``cfg.diagnose`` asks for.
        run_dir: where ``diagnose.csv`` goes.
        scalars: where the scalars go.
    """

    def __init__(self, probe, run_dir: Path, scalars: Scalars):
        from qtopt_torchrl.diagnosis import PROBE_COLUMNS

        self.probe, self.scalars = probe, scalars
        self.table = RunTable(Path(run_dir) / "diagnose.csv", PROBE_COLUMNS)

    @classmethod
    def of(cls, cfg, run_dir: Path, scalars: Scalars) -> CriticProbe | None:
        """The probe of ``cfg.diagnose`` (``None`` where it is off: ``diagnose.interval_frames`` unset)."""
        from qtopt_torchrl.diagnosis import DiagnosisProbe

        probe = DiagnosisProbe.of(cfg)
        return None if probe is None else cls(probe, run_dir, scalars)

    def due(self, frames: int) -> bool:
        return self.probe.due(frames)

    def run(self, trainer) -> None:
        """Probe ``trainer``'s critic now (``DiagnosisProbe.run``)."""
        row = self.probe.run(trainer)
        self.table.append(row)
        self.scalars({f"diagnose/{k}": v for k, v in row.items() if k not in ("frames", "updates")})
        log.info(
            "critic probe at frame %d: bias %+.2f, Spearman %.2f, best-action agreement %.2f (chance %.2f), %.1f s",
            row["frames"], row["bias_mean"], row["spearman_mean"], row["best_action_agreement"],
            row["chance_agreement"], row["seconds"])

    def resumed(self, frames: int) -> None:
        """The run resumed at ``frames``: the next probe is due at the next multiple of the interval, and
        ``diagnose.csv`` keeps the rows up to the checkpoint."""
        self.probe.scheduled_after(frames)
        self.table.truncate(frames)
