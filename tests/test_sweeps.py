"""Rerunnable sweeps (``qtopt_torchrl/sweeps.py``): stable job directories, a rerun that skips finished jobs,
resumes stopped ones and starts the rest, and the done / partial / missing listing of ``analysis table``."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.records import EVAL_COLUMNS
from qtopt_torchrl.analysis.curves import load_run, seed_aucs
from qtopt_torchrl.sweeps import job_dirname, job_score, job_status, prepare_job

from test_end_to_end import ROOT

CONFIG = {"experiment_name": "figX", "seed": 1, "resume": False, "threads": 1, "logging": {"progress": False},
          "agent": {"name": "qtopt", "hidden_sizes": [32, 32]}}


def _job(path: Path, *, config=CONFIG, done=False, checkpoint=False, evals=False) -> Path:
    path.mkdir(parents=True)
    (path / "config.yaml").write_text(yaml.safe_dump(config))
    if evals:
        (path / "eval.csv").write_text("frames,return_mean\n0,-10\n300,-5\n")
    if checkpoint:
        (path / "checkpoint").mkdir()
        (path / "checkpoint" / "state.pt").write_bytes(b"")
    if done:
        (path / "final_eval.json").write_text(json.dumps({"mean": -4.5}))
    return path


def test_job_directories_are_the_overrides_or_the_swept_ones_and_a_hash():
    assert job_dirname("data=mixed,seed=133156,variant=pal", {"variant": "pal,per"}) == "data=mixed,seed=133156,variant=pal"
    long = "agent.hidden_sizes=[32,32],batch_size=32,data.offline_path=/tmp/x,data=mixed,seed=1," + "x=1," * 30 + "variant=pal"
    name = job_dirname(long, {"variant": "pal,per", "data": "online,mixed", "seed": "1,2"})
    assert name.startswith("data=mixed,seed=1,variant=pal-") and "/" not in name and len(name) < 140
    assert name == job_dirname(long, {"variant": "pal,per", "data": "online,mixed", "seed": "1,2"})  # stable
    assert name != job_dirname(long.replace("batch_size=32", "batch_size=64"), {"variant": "", "data": "", "seed": ""})


def test_a_job_is_skipped_resumed_or_restarted_by_what_its_directory_holds(tmp_path, capsys):
    cfg = OmegaConf.create(CONFIG)
    done = _job(tmp_path / "done", done=True, checkpoint=True, evals=True)
    assert job_status(done) == "done"
    plan = prepare_job(OmegaConf.create({**CONFIG, "threads": 2, "resume": False}), done)  # (threads: same job)
    assert plan.cfg is None and plan.score == -4.5 and "done (final_eval.json), skipped" in capsys.readouterr().err

    partial = _job(tmp_path / "partial", checkpoint=True, evals=True)
    (partial / "FAILED.txt").write_text("RuntimeError: killed\n")
    assert job_status(partial) == "partial"
    plan = prepare_job(cfg, partial)
    assert plan.status == "partial" and plan.cfg.resume is True and cfg.resume is False
    assert not (partial / "FAILED.txt").exists() and (partial / "FAILED.previous.txt").exists()

    early = _job(tmp_path / "early", evals=True)  # stopped before its first checkpoint: nothing to resume
    assert job_status(early) == "partial"
    plan = prepare_job(cfg, early)
    assert plan.cfg is cfg and not (early / "eval.csv").exists() and (early / "interrupted" / "eval.csv").exists()
    assert job_status(tmp_path / "never") == "missing" and prepare_job(cfg, tmp_path / "never").cfg is cfg

    changed = {**CONFIG, "agent": {"name": "qtopt", "hidden_sizes": [64, 64]}}
    for path in (done, partial):
        with pytest.raises(ConfigError, match=r"another config \(differs in agent.hidden_sizes\)"):
            prepare_job(OmegaConf.create(changed), path)


def test_a_job_scores_its_final_or_its_whole_curve_as_eval_objective_says(tmp_path):
    # what the sweeper (Optuna's TPE) maximises: the final evaluation, or the curve's area per frame
    done = _job(tmp_path / "done", done=True)  # final -4.5

    def curve(*points):  # eval.csv with the trainer's columns
        rows = [",".join(map(str, (f, 0, 0.0, r, 1.0, 0.0, 150, 0.0, 0))) for f, r in points]
        (done / "eval.csv").write_text(",".join(EVAL_COLUMNS) + "\n" + "\n".join(rows) + "\n")

    curve((0, -10), (300, -5))
    final = OmegaConf.create({**CONFIG, "eval": {"objective": "final"}})
    auc = OmegaConf.create({**CONFIG, "eval": {"objective": "auc"}})
    assert prepare_job(final, done).score == -4.5 and job_score(final, done, -4.5) == -4.5
    assert prepare_job(auc, done).score == pytest.approx(-7.5) and job_score(auc, done, -4.5) == pytest.approx(-7.5)
    curve((0, -10), (100, 2), (300, -5))  # trapezoids: (-4 * 100 - 1.5 * 200) / 300
    assert job_score(auc, done, -4.5) == pytest.approx(-700 / 300)
    assert job_score(auc, done, -4.5) == pytest.approx(seed_aucs([load_run(done)])[0])  # the analysis's AUC
    assert job_score(auc, done, None) is None  # (a job that returned nothing: a failure, recorded as such)


TINY = [
    "experiment=fig5_pal", "hydra.sweeper.params.variant=vanilla", "hydra.sweeper.params.data=online",
    'hydra.sweeper.params.seed="1,2,3"', "frames_scale=0.004", "collector.num_envs=1", "batch_size=32",
    "agent.hidden_sizes=[32,32]", "cem.num_samples=16", "cem.num_elites=4", "data.warmup_frames=150",
    "eval.interval_frames=300", "eval.episodes=1", "eval.final_episodes=1", "checkpoint.interval_frames=300",
    "replay.capacity=5000", "training.updates_per_rollout=8", "logging.progress=false", "logging.tensorboard=false",
    "threads=1",
]


def _sweep(sweep_dir: Path, **kwargs):
    cmd = [sys.executable, str(ROOT / "run.py"), "-m", *TINY, f"hydra.sweep.dir={sweep_dir}"]
    return subprocess.Popen(cmd, cwd="/", stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, **kwargs)


def _table(sweep_dir: Path) -> str:
    done = subprocess.run([sys.executable, "-m", "qtopt_torchrl.analysis", "table", str(sweep_dir)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_an_interrupted_sweep_run_again_skips_resumes_and_starts_its_jobs(tmp_path):
    """Kill a sweep (SIGKILL, as a closed terminal or a crash) once its first job finished and its second wrote
    a checkpoint; ``analysis table`` lists 1 done, 1 partial, 1 missing; the same command then skips the first,
    resumes the second from its checkpoint and runs the third; a third run does nothing."""
    sweep_dir = tmp_path / "sweep"
    proc = _sweep(sweep_dir)
    deadline = time.time() + 500
    try:
        while time.time() < deadline and proc.poll() is None:
            finished = list(sweep_dir.glob("*seed=1,*/final_eval.json"))
            if finished and list(sweep_dir.glob("*seed=2,*/checkpoint/state.pt")):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the sweep ended before it could be interrupted: " + proc.stderr.read()[-2000:]
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    [first], [second] = sweep_dir.glob("*seed=1,*"), sweep_dir.glob("*seed=2,*")
    assert not (second / "final_eval.json").exists() and not list(sweep_dir.glob("*seed=3,*"))
    listing = _table(sweep_dir)
    assert "3 (1 done, 1 partial, 1 missing)" in listing, listing
    assert f"partial: {second}" in listing and "missing: " in listing and "seed=3," in listing
    first_eval = (first / "eval.csv").read_text()

    proc = _sweep(sweep_dir)
    out, err = proc.communicate(timeout=500)
    assert proc.returncode == 0, err[-3000:]
    assert f"job {first.name}: done (final_eval.json), skipped" in err
    assert f"job {second.name}: partial, resuming from checkpoint" in err, err[-3000:]
    assert "resumed from" in out + err + (second / "run.log").read_text()  # (the trainer's log line)
    assert "3 jobs, 0 failed" in err
    assert (first / "eval.csv").read_text() == first_eval  # untouched
    frames = [int(line.split(",")[0]) for line in (second / "eval.csv").read_text().splitlines()[1:]]
    assert frames == sorted(set(frames)) and frames[-1] >= 1200  # resumed: no evaluation written twice
    assert all(job_status(job) == "done" for job in sweep_dir.glob("*seed=*"))
    assert "3 (3 done, 0 partial, 0 missing)" in _table(sweep_dir)

    proc = _sweep(sweep_dir)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0 and err.count("done (final_eval.json), skipped") == 3, err[-3000:]


def test_only_the_latest_failure_of_an_unfinished_job_counts(tmp_path):
    # A rerun sets an earlier attempt's FAILED.txt aside (interrupted/) or the job finishes since: neither is a
    # failure any more, for the sweep's report and for analysis table / plot / compare alike.
    from qtopt_torchrl.analysis.curves import scan
    from qtopt_torchrl.sweeps import failed_jobs

    rows = "frames,updates,wall_time_s,return_mean,return_std,reward_per_step,episode_length,train_return,train_episodes\n"
    rows += "0,0,1,-10,1,-0.1,150,-10,0\n2048,100,2,-5,1,-0.05,150,-6,8\n"
    set_aside = _job(tmp_path / "set_aside", done=True, evals=True)
    (set_aside / "eval.csv").write_text(rows)
    (set_aside / "interrupted").mkdir()
    (set_aside / "interrupted" / "FAILED.txt").write_text("ConfigError: dataset datasets/reacher-online does not exist\n")
    (set_aside / "interrupted" / "eval.csv").write_text(rows)
    finished_since = _job(tmp_path / "finished_since", done=True, evals=True)
    (finished_since / "eval.csv").write_text(rows)
    (finished_since / "FAILED.txt").write_text("RuntimeError: stale\n")
    failing = _job(tmp_path / "failing")
    (failing / "FAILED.txt").write_text("ConfigError: still wrong\n\nTraceback ...\n")
    assert failed_jobs(tmp_path) == [(failing, "ConfigError: still wrong")]
    assert scan(tmp_path).failed == [(failing, "ConfigError: still wrong")]


def test_a_sweep_whose_datasets_are_missing_stops_before_its_first_job(tmp_path):
    # Without this check the on-policy jobs ran for hours before every mixed job failed on its dataset.
    sweep_dir = tmp_path / "sweep"
    overrides = [o if o != "hydra.sweeper.params.data=online" else 'hydra.sweeper.params.data="online,mixed"' for o in TINY]
    cmd = [sys.executable, str(ROOT / "run.py"), "-m", *overrides, f"data.offline_path={tmp_path / 'no-dataset'}",
           f"hydra.sweep.dir={sweep_dir}"]
    done = subprocess.run(cmd, cwd="/", capture_output=True, text=True, timeout=300)
    assert done.returncode == 1
    assert "datasets that do not exist, so no job was started" in done.stderr and "Traceback" not in done.stderr
    assert (f"{tmp_path / 'no-dataset'} (3 jobs): make it with python run.py env=reacher variant=vanilla "
            f"total_frames=300000 data.save_dataset=true data.dataset_path={tmp_path / 'no-dataset'}") in done.stderr
    assert not any(p.name == "eval.csv" for p in sweep_dir.rglob("*")) if sweep_dir.exists() else True


def test_the_tuning_recipe_runs_optunas_trials_and_keeps_the_best_score(tmp_path):
    """``run.py -m tune=lean``: Optuna's TPE proposes the searched keys within their ranges, each trial trains and
    returns its curve's area (``eval.objective=auc``), and the study's best value is the best trial's score."""
    sweep_dir = tmp_path / "study"
    cmd = [sys.executable, str(ROOT / "run.py"), "-m", "tune=lean", "env=pendulum", "hydra.sweeper.n_trials=2",
           "hydra.sweeper.n_jobs=1", "total_frames=800", "data.warmup_frames=200", "collector.num_envs=1",
           "batch_size=32", "agent.hidden_sizes=[32,32]", "eval.interval_frames=400", "eval.episodes=1",
           "logging.progress=false", "logging.tensorboard=false", "threads=1", f"hydra.sweep.dir={sweep_dir}"]
    done = subprocess.run(cmd, cwd="/", capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    jobs = sorted(p.parent for p in sweep_dir.glob("*/eval.csv"))
    assert len(jobs) == 2, jobs
    scores = []
    for job in jobs:
        config = yaml.safe_load((job / "config.yaml").read_text())
        assert config["eval"]["objective"] == "auc" and 2 <= config["search"]["local_samples"] <= 15
        assert 1e-4 <= config["optim"]["lr"] <= 3e-3 and 0.02 <= config["search"]["local_std"] <= 0.5
        scores.append(job_score(OmegaConf.create(config), job, 0.0))
    assert len({(yaml.safe_load((j / "config.yaml").read_text())["optim"]["lr"]) for j in jobs}) == 2  # two trials
    best = yaml.safe_load((sweep_dir / "optimization_results.yaml").read_text())
    assert best["best_value"] == pytest.approx(max(scores))
