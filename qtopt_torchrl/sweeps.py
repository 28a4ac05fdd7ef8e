"""Multirun plumbing: a failed job is recorded and the sweep goes on; the failures are listed at the end; a
sweep run again skips its finished jobs, resumes its partial ones and starts the rest (``prepare_job``).

Each job that raises writes ``FAILED.txt`` (the one-line error, then the traceback) into its own run
directory. ``SweepReport`` (a Hydra callback, registered in ``conf/config.yaml``) prints, when the
multirun ends, how many jobs ran and which failed, with their first line, and the analysis commands
for the sweep's directory; ``run.py`` then exits 1 if any job failed. Each job's progress bar is
labelled with ``job_label``.
"""
from __future__ import annotations

import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

import yaml
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf, open_dict

FAILED = "FAILED.txt"


def in_multirun() -> bool:
    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def record_failure(error: BaseException) -> Path:
    """Write the job's error to ``FAILED.txt`` in its run directory and say so on stderr."""
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    first = f"{type(error).__name__}: {error}".splitlines()[0]
    (run_dir / FAILED).write_text(first + "\n\n" + "".join(traceback.format_exception(error)))
    print(f"job {HydraConfig.get().job.num} failed ({first}); the sweep goes on", file=sys.stderr)
    return run_dir


ASIDE = "interrupted"  # where a restarted job's earlier attempt's files go (prepare_job)


def failed_jobs(root: Path) -> list[tuple[Path, str]]:
    """The jobs under ``root`` whose latest attempt failed, with the error's first line: a ``FAILED.txt`` in the
    job's own directory (not one set aside in ``interrupted/`` by a rerun) of a job that has not finished since."""
    found = []
    for path in sorted(Path(root).rglob(FAILED)):
        job = path.parent
        if job.name == ASIDE or ASIDE in job.relative_to(root).parts or job_status(job) == "done":
            continue
        lines = path.read_text(errors="replace").splitlines()
        found.append((job, lines[0] if lines else "(empty FAILED.txt)"))
    return found


class SweepReport(Callback):
    """Before a multirun: the datasets its jobs read exist (``missing_datasets``). At its end: the jobs run and
    the failed ones (``failed_jobs``)."""

    def on_multirun_start(self, config, **kwargs) -> None:
        missing = missing_datasets(config)
        if missing:
            shown = "; ".join(f"{path} ({n} job{'s' if n > 1 else ''}): make it with {make}"
                              for path, (n, make) in missing.items())
            print(f"the sweep's mixed or offline jobs read datasets that do not exist, so no job was started: {shown} "
                  f"(the paper's vanilla online run at the env's full budget; README, \"Offline data\")",
                  file=sys.stderr)
            sys.exit(1)

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        jobs = sorted(p.parent for p in sweep_dir.rglob(".hydra/config.yaml") if p.parent.parent != sweep_dir.parent)
        failed = failed_jobs(sweep_dir)
        print(f"sweep {sweep_dir}: {len(jobs)} jobs, {len(failed)} failed", file=sys.stderr)
        for job, first in failed:
            print(f"  FAILED {job}: {first}", file=sys.stderr)
        global SWEEP_FAILED
        SWEEP_FAILED = len(failed)
        from qtopt_torchrl.summary import python_command

        python = python_command()
        print(f"its figures and tables:\n  {python} -m qtopt_torchrl.analysis plot {sweep_dir}\n"
              f"  {python} -m qtopt_torchrl.analysis table {sweep_dir}", file=sys.stderr)


SWEEP_FAILED = 0  # failed jobs of the multirun that just ended: run.py exits 1 when there were any


def job_label(cfg) -> str | None:
    """``job 3: reacher-qtopt-pal-mixed seed 1``: which job a progress bar belongs to (None outside a sweep)."""
    if not in_multirun():
        return None
    from qtopt_torchrl.config import run_name

    def get(key, default=None):
        return OmegaConf.select(cfg, key, default=default)

    name = run_name(get("env.name"), get("agent.name"), get("variant_name"), get("replay.name"),
                    get("replay.prioritize"), get("exploration.name"), get("loss.name"), get("data.mode"),
                    get("distributed.name", "none"))
    return f"job {HydraConfig.get().job.num}: {name} seed {get('seed')}"


# ---------------------------------------------------------------- rerunnable sweeps (stable job directories)
# A sweep's jobs live in multirun/<experiment_name>/<job dir>, the job dir derived from the job's overrides
# (conf/config.yaml: hydra.sweep), so the same command run again finds them: a finished job is skipped, one
# stopped after a checkpoint resumes from it (the trainer's resume=true), the rest start.

JOB_DIR_MAX = 120  # longer override lists (a test's dozen tiny-budget overrides) get a hash in the name
IGNORED_KEYS = ("resume", "threads", "logging.")  # config keys that do not change what a job computes
PROGRESS_FILES = ("eval.csv", "config.yaml", "tensorboard", FAILED)  # what a job writes before its first checkpoint


def sweep_name(experiment_name, stamp: str) -> str:
    """The sweep directory's name (resolver ``sweep_name``): the figure's ``experiment_name``, stable across
    reruns; the launch time for sweeps of no figure."""
    return str(experiment_name) if experiment_name not in (None, "", "None") else stamp


def job_dirname(override_dirname: str, swept=None) -> str:
    """A job's directory name (resolver ``job_dir``) from Hydra's ``override_dirname`` (its overrides, sorted):
    as is where short and path-safe; else the overrides of the keys in ``swept`` (the sweeper's params: what
    tells the sweep's jobs apart) and a hash of the whole, so it stays readable, unique and stable."""
    if len(override_dirname) <= JOB_DIR_MAX and "/" not in override_dirname:
        return override_dirname or "defaults"
    import hashlib

    keys = set(swept or ())
    named = ",".join(item for item in override_dirname.split(",") if item.split("=", 1)[0] in keys)
    return f"{named.replace('/', '_')[:JOB_DIR_MAX]}-{hashlib.sha256(override_dirname.encode()).hexdigest()[:12]}"


def job_status(run_dir: Path) -> str:
    """``done`` (``final_eval.json`` written), ``partial`` (evaluations or a checkpoint, no final evaluation) or
    ``missing`` (nothing of the job's own yet)."""
    from qtopt_torchrl.checkpoint import find_checkpoint

    run_dir = Path(run_dir)
    if (run_dir / "final_eval.json").is_file():
        return "done"
    if (run_dir / "eval.csv").is_file() or find_checkpoint(run_dir) is not None:
        return "partial"
    return "missing"


@dataclass
class JobPlan:
    """What a sweep job does: ``status`` as found (``job_status``), the config to train with (``resume=true``
    for a partial one) or ``None`` when it is done, and then its score (``job_score``)."""

    status: str
    cfg: DictConfig | None
    score: float | None = None


def prepare_job(cfg: DictConfig, run_dir: Path | None = None) -> JobPlan:
    """Plan a sweep job in its (stable) run directory: skip it if it finished with this config, resume it from
    its checkpoint if it stopped after one, else start it (moving what an attempt without a checkpoint left,
    ``PROGRESS_FILES``, into ``interrupted/``). A finished or resumable run of another config is refused (a
    ``ConfigError``: the job is recorded as failed and the sweep goes on)."""
    import json
    import shutil

    from qtopt_torchrl.checkpoint import find_checkpoint
    from qtopt_torchrl.config import config_differences
    from qtopt_torchrl.errors import ConfigError

    run_dir = Path(run_dir if run_dir is not None else HydraConfig.get().runtime.output_dir)
    status = job_status(run_dir)
    checkpoint = find_checkpoint(run_dir)
    if status == "done" or checkpoint is not None:
        saved_path = run_dir / "config.yaml"
        saved = yaml.safe_load(saved_path.read_text()) if saved_path.is_file() else None
        differ = ["<config.yaml missing>"] if saved is None else [
            d.key for d in config_differences(OmegaConf.to_container(cfg, resolve=True), saved, IGNORED_KEYS)]
        if differ:
            shown = ", ".join(differ[:6]) + (f" and {len(differ) - 6} more" if len(differ) > 6 else "")
            raise ConfigError(
                f"{run_dir} holds a {'finished' if status == 'done' else 'partial'} run of another config (differs in "
                f"{shown}): move that directory away to run this job again"
            )
    if status == "done":
        final = json.loads((run_dir / "final_eval.json").read_text())
        print(f"job {run_dir.name}: done (final_eval.json), skipped", file=sys.stderr)
        return JobPlan("done", None, job_score(cfg, run_dir, final.get("mean")))
    if checkpoint is not None:
        if (run_dir / FAILED).exists():  # (an earlier attempt's error, kept beside the run)
            (run_dir / FAILED).replace(run_dir / "FAILED.previous.txt")
        print(f"job {run_dir.name}: partial, resuming from {checkpoint.name}", file=sys.stderr)
        resumed = cfg.copy()
        with open_dict(resumed):
            resumed.resume = True
        return JobPlan("partial", resumed)
    left = [run_dir / name for name in PROGRESS_FILES if (run_dir / name).exists()]
    if left:
        aside = run_dir / "interrupted"
        shutil.rmtree(aside, ignore_errors=True)
        aside.mkdir()
        for path in left:
            path.replace(aside / path.name)
        print(f"job {run_dir.name}: stopped before its first checkpoint, restarting (its files: {aside})", file=sys.stderr)
    return JobPlan(status, cfg)


def job_score(cfg: DictConfig, run_dir: Path, final_return: float | None) -> float | None:
    """What a sweep job returns to its sweeper (Optuna's maximises it), by ``eval.objective``: ``final``, the final
    evaluation's mean (the last curve evaluation's where ``eval.final_episodes=0``); ``auc``, the area under the
    run's evaluation curve per frame (its mean over training, ``analysis``'s AUC), which averages the noise of
    all its 10-episode evaluations where the last one carries only its own (a standard error of about 3 on Reacher)."""
    if final_return is None or OmegaConf.select(cfg, "eval.objective", default="final") == "final":
        return final_return
    return curve_mean(run_dir)


def curve_mean(run_dir: Path) -> float:
    """The area per frame under a run's evaluation curve (``eval.csv``'s ``return_mean`` over ``frames``): one run's
    AUC, as ``analysis.curves.seed_aucs`` computes it (both call ``area_per_frame``), read here without the analysis
    package, which sits above this module (it lists a sweep's jobs)."""
    import csv

    with (Path(run_dir) / "eval.csv").open() as f:
        rows = list(csv.DictReader(f))
    return area_per_frame([float(r["frames"]) for r in rows], [float(r["return_mean"]) for r in rows])


def area_per_frame(frames, values) -> float:
    """The trapezoid area under ``values`` over ``frames``, per frame of their span (the last value where the span
    is a single point): the project's AUC of one curve."""
    import numpy as np

    frames, values = np.asarray(frames, dtype=float), np.asarray(values, dtype=float)
    span = frames[-1] - frames[0]
    return float(np.trapezoid(values, frames) / span) if span > 0 else float(values[-1])


if not OmegaConf.has_resolver("job_dir"):  # (conf/config.yaml: hydra.sweep, the stable job directories)
    OmegaConf.register_new_resolver("job_dir", job_dirname)
    OmegaConf.register_new_resolver("sweep_name", sweep_name)


def expected_jobs(sweep_dir: Path) -> list[Path] | None:
    """The job directories a sweep launched from ``sweep_dir/multirun.yaml`` has (Hydra's basic sweep: the
    product of its swept values), or ``None`` where there is no ``multirun.yaml`` or its jobs do not live in
    ``job_dir`` directories."""
    from hydra._internal.config_loader_impl import get_overrides_dirname
    from hydra.core.override_parser.overrides_parser import OverridesParser

    path = Path(sweep_dir) / "multirun.yaml"
    if not path.is_file():
        return None
    hydra = yaml.safe_load(path.read_text()).get("hydra", {})
    if "job_dir:" not in str(hydra.get("sweep", {}).get("subdir", "")):
        return None
    naming = hydra["job"]["config"]["override_dirname"]
    parser = OverridesParser.create()
    jobs = []
    for job in job_overrides(hydra) or ():
        name = get_overrides_dirname(parser.parse_overrides(job), list(naming["exclude_keys"]),
                                     naming["item_sep"], naming["kv_sep"])
        jobs.append(Path(sweep_dir) / job_dirname(name, hydra.get("sweeper", {}).get("params") or {}))
    return jobs


def job_overrides(hydra: dict) -> list[list[str]] | None:
    """Each job's overrides (the sweep's task overrides, then its swept values) of a basic-sweeper multirun, from
    its ``hydra`` config (a dict); ``None`` for another sweeper (Optuna's trials are drawn as it goes)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    sweeper = hydra.get("sweeper", {}) or {}
    if "BasicSweeper" not in str(sweeper.get("_target_", "BasicSweeper")):
        return None
    params = [f"{key}={value}" for key, value in (sweeper.get("params") or {}).items()]
    parser = OverridesParser.create()
    overrides = parser.parse_overrides(params + list(hydra["overrides"]["task"]))
    return [job for batch in BasicSweeper.split_arguments(overrides, None) for job in batch]


def missing_datasets(config) -> dict[str, tuple[int, str]]:
    """The datasets a multirun's mixed and offline jobs read that are not there: path -> (jobs that read it, the
    command that makes it). Each job's config is composed as Hydra will compose it."""
    from hydra import compose

    hydra = OmegaConf.to_container(config.hydra, resolve=False)
    jobs = job_overrides(hydra)
    missing: dict[str, tuple[int, str]] = {}
    for job in jobs or ():
        try:
            cfg = compose(config_name="config", overrides=[o for o in job if not o.startswith("hydra")])
        except Exception:  # noqa: BLE001  (the job itself will say what is wrong with its overrides)
            continue
        path = OmegaConf.select(cfg, "data.offline_path", default=None)
        if cfg.data.mode in ("mixed", "offline") and path and not (Path(path) / "manifest.json").is_file():
            make = (f"python run.py env={cfg.env.name} variant=vanilla total_frames={cfg.env.paper_frames} "
                    f"data.save_dataset=true data.dataset_path={path}")
            n, make = missing.get(str(path), (0, make))
            missing[str(path)] = (n + 1, make)
    return missing


def sweep_status(root: Path) -> dict[str, list[Path]]:
    """The jobs under ``root`` by ``job_status``: those ``multirun.yaml`` lists (``expected_jobs``) and those
    with a directory of their own (``.hydra/config.yaml`` or ``eval.csv``)."""
    root = Path(root)
    jobs = set(expected_jobs(root) or [])
    jobs |= {p.parent.parent for p in root.rglob(".hydra/config.yaml")} | {p.parent for p in root.rglob("eval.csv")}
    jobs = {j for j in jobs if j.name != ASIDE}
    found: dict[str, list[Path]] = {"done": [], "partial": [], "missing": []}
    for job in sorted(jobs):
        found[job_status(job)].append(job)
    return found


def format_status(found: dict[str, list[Path]], root: Path) -> str:
    """``sweep_status`` as lines: the counts, then each job not done, with its last evaluated frame."""
    total = sum(map(len, found.values()))
    lines = [f"jobs under {root}: {total} ({len(found['done'])} done, {len(found['partial'])} partial, "
             f"{len(found['missing'])} missing)"]
    for job in found["partial"]:
        lines.append(f"  partial: {job}{_last_frame(job)}")
    for job in found["missing"]:
        lines.append(f"  missing: {job}")
    return "\n".join(lines)


def _last_frame(job: Path) -> str:
    try:
        rows = (job / "eval.csv").read_text().strip().splitlines()
        return f" (last evaluation at frame {rows[-1].split(',')[0]})" if len(rows) > 1 else ""
    except OSError:
        return ""
