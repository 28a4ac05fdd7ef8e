"""What a finished run says at its end: where its results are and what it reached; and what a stopped one says.

``run_summary`` is printed at the end of ``Trainer.train`` and written to the run's ``run.log``, so a
new user need not guess where the outputs went or which number to read. ``interrupted_message`` is the one line of
a run stopped by Ctrl-C: how to resume it.
"""
from __future__ import annotations

import os
import shlex
import sys
from pathlib import Path

from omegaconf import OmegaConf


def _duration(seconds: float) -> str:
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    if hours:
        return f"{hours} h {minutes} min {secs} s"
    return f"{minutes} min {secs} s" if minutes else f"{secs} s"


def python_command() -> str:
    """The interpreter that runs this process, as a pasted command would need it: ``.venv/bin/python`` (relative
    where it is below the working directory), so that a printed command works outside the activated venv too."""
    return _shown(Path(sys.executable)) if sys.executable else "python"


def _shown(path: Path) -> str:
    """``path`` relative to the working directory where it is below it (``outputs/...``, as the README
    writes it), else absolute."""
    cwd = Path.cwd()
    inside = cwd != Path(cwd.anchor) and Path(path).resolve().is_relative_to(cwd)
    return os.path.relpath(path) if inside else str(path)


def run_summary(cfg, run_dir: Path, frames: int, updates: int, wall_time_s: float, last_eval, final,
                train_episodes: int | None = None) -> str:
    """The end-of-run summary, one item a line.

    Args:
        cfg: the run's config.
        run_dir: its directory.
        frames, updates, wall_time_s: the counters at the end.
        last_eval: the last curve evaluation (``EvalResult``) or None.
        final: the final evaluation (``FinalEval`` of ``final_eval.json``) or None (``eval.final_episodes=0``).
        train_episodes: training episodes (rollouts) that ended, if counted.
    """
    run_dir = Path(run_dir)
    shown, python = _shown(run_dir), python_command()
    variant, recipe = cfg.get("variant_name") or "run", recipe_choice()
    trained = f"{variant} {cfg.agent.name}" + (  # (the default variant is trained by any recipe: say which)
        f" (recipe={recipe})" if recipe is not None and recipe != variant else "")
    block = OmegaConf.select(cfg, "data.rollout_frames", default=None)  # (fixed rollouts: what the count counts)
    rollouts = "training episodes" if not block else f"training rollouts of {block} frames"
    lines = [
        f"Done: {trained} on {cfg.env.id}, seed {cfg.seed}"
        + (f", {cfg.experiment_name}" if cfg.get("experiment_name") else ""),
        f"  {frames:,} frames, "
        + (f"{train_episodes:,} {rollouts}, " if train_episodes is not None else "")
        + f"{updates:,} updates in {_duration(wall_time_s)}",
    ]
    if final is not None:
        solved = (f", {final.solved_share:.0%} of episodes at or above the solved threshold {final.solved_threshold:g}"
                  if final.solved_threshold is not None else "")
        lines.append(
            f"  final evaluation ({final.episodes} deterministic episodes, seed {final.seed}): "
            f"{final.mean:.2f} +- {final.stderr:.2f} (s.e.), median {final.median:.2f}{solved}"
        )
    if last_eval is not None:
        lines.append(f"  last curve evaluation ({cfg.eval.episodes} episodes): {last_eval.return_mean:.2f}")
    lines.append(f"  results in {shown}/:")
    items = [
        ("eval.csv", "one row per evaluation (frames, updates, return, reward per step)"),
        ("final_eval.json", "the final evaluation: judge the agent on this"),
        ("config.yaml", "the resolved config"),
        ("machine.json", "the CEM's precision, CPU and torch it ran with (its numbers depend on them)"),
        ("checkpoint", "weights and buffers: resume=true hydra.run.dir=" + shown),
        ("dataset", "the online buffer saved as an offline dataset (data=mixed data.offline_path=...)"),
        ("tensorboard", f"{python} -m tensorboard.main --logdir {shown}/tensorboard"),
        ("csv", f"the logged scalars, a CSV file each ({shown}/csv/scalars/)"),
        ("mlflow.db", f"the MLflow store: mlflow ui --backend-store-uri sqlite:///{shown}/mlflow.db"),
        ("wandb", f"the W&B run's files (offline: wandb sync {shown}/wandb/offline-run-*)"),
        ("run.log", "this run's log"),
    ]
    for name, what in items:
        if (run_dir / name).exists():
            lines.append(f"    {name + ('/' if (run_dir / name).is_dir() else ''):<17}{what}")
    saved = OmegaConf.select(cfg, "data.dataset_path", default=None) if OmegaConf.select(
        cfg, "data.save_dataset", default=False) else None
    if saved and Path(saved).resolve() != (run_dir / "dataset").resolve():
        lines.append(f"  its dataset: {_shown(Path(saved))} (data=mixed data.offline_path={_shown(Path(saved))})")
    lines.append(f"  watch it:  {python} -m qtopt_torchrl.evaluate {shown} --video {shown}/agent.mp4")
    lines.append(f"  its curve: {python} -m qtopt_torchrl.analysis plot {shown}")
    return "\n".join(lines)


def recipe_choice() -> str | None:
    """The ``recipe`` group this Hydra run composed (``lean_proposal``, ``paper``, ...), or None outside one."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    return HydraConfig.get().runtime.choices.get("recipe")


def interrupted_message(cfg, run_dir: Path, frames: int) -> str:
    """What a run stopped by Ctrl-C says: the frame it stopped at, the checkpoint that is intact, and the command
    that resumes it (this command's overrides, with ``resume=true`` and its run dir)."""
    from hydra.core.hydra_config import HydraConfig

    from qtopt_torchrl.checkpoint import describe_disk, find_checkpoint

    overrides = []
    if HydraConfig.initialized():
        overrides = [o for o in HydraConfig.get().overrides.task
                     if not o.startswith(("hydra.run.dir=", "resume=", "hydra.sweep"))]
    shown = _shown(Path(run_dir))
    script = _shown(Path(sys.argv[0]).absolute()) if sys.argv and sys.argv[0].endswith("run.py") else "run.py"
    command = " ".join([python_command(), script, *(shlex.quote(o) for o in overrides), "resume=true",
                        f"hydra.run.dir={shlex.quote(shown)}"])
    if find_checkpoint(Path(run_dir)) is None:
        return (f"stopped (Ctrl-C) at frame {frames:,}, before the first checkpoint: {command} starts it again "
                f"from frame 0")
    return f"stopped (Ctrl-C) at frame {frames:,}; {describe_disk(Path(run_dir))}: resume with {command}"
