"""Analysis on synthetic runs with known curves; experiments compose; a tiny multirun through the launcher."""
import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hydra import compose, initialize_config_dir
from scipy.signal import savgol_filter

from qtopt_torchrl.analysis import aggregate, group_runs, plot_figure, scan, smooth, table
from qtopt_torchrl.errors import ConfigError

from test_end_to_end import ROOT

FRAMES = np.arange(0, 2048 * 20, 2048)


def _fake_run(path: Path, variant: str, seed: int, returns, scale=1.0):
    path.mkdir(parents=True)
    config = {"experiment_name": "figX", "variant_name": variant, "seed": seed, "frames_scale": scale,
              "total_frames": int(FRAMES[-1]), "env": {"id": "ReacherBulletEnv-v0", "name": "reacher"},
              "loss": {"name": "pal" if variant == "pal" else "huber"}}
    (path / "config.yaml").write_text(yaml.safe_dump(config))
    (path / ".hydra").mkdir()
    (path / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    with (path / "eval.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["frames", "updates", "wall_time_s", "return_mean", "return_std", "reward_per_step",
                         "episode_length", "train_return"])
        for frame, value in zip(FRAMES, returns):
            writer.writerow([frame, frame // 5, frame / 100, value, 0, 0, 150, 0])


@pytest.fixture
def sweep(tmp_path):
    rng = np.random.default_rng(0)
    curves = {}
    for v, variant in enumerate(["vanilla", "pal"]):
        for s, seed in enumerate([1, 2, 3]):
            returns = np.linspace(-20, 10 + 5 * v, len(FRAMES)) + s  # seeds offset by 0, 1, 2
            curves[(variant, seed)] = returns
            _fake_run(tmp_path / f"{v * 3 + s}", variant, seed, returns)
    return tmp_path, curves


def test_aggregation_known_mean_min_max(sweep):
    root, curves = sweep
    grouped = group_runs(scan(root).runs)
    assert set(grouped) == {"figX"} and set(grouped["figX"]) == {"vanilla", "pal"}  # seeds averaged, not curves
    frames, mean, low, high = aggregate(grouped["figX"]["pal"])
    truth = np.stack([curves[("pal", s)] for s in (1, 2, 3)])
    assert np.array_equal(frames, FRAMES)
    assert np.allclose(mean, truth.mean(0)) and np.allclose(low, truth.min(0)) and np.allclose(high, truth.max(0))
    assert np.allclose(high - low, 2.0)


def test_an_option_added_after_some_runs_does_not_split_their_curve(sweep):
    """Runs made before an option existed lack its key; with one value among the others it is no curve."""
    root, _ = sweep
    for name in ("0", "3"):  # vanilla seed 1 and pal seed 1 were made by a newer version
        config = yaml.safe_load((root / name / "config.yaml").read_text())
        config["collector"] = {"num_envs": 1}
        (root / name / "config.yaml").write_text(yaml.safe_dump(config))
    grouped = group_runs(scan(root).runs)["figX"]
    assert {label: len(runs) for label, runs in grouped.items()} == {"vanilla": 3, "pal": 3}


def test_smoothing_equals_scipy():
    values = np.random.default_rng(1).normal(size=40)
    assert np.allclose(smooth(values), savgol_filter(values, 15, 4))
    assert np.allclose(smooth(values[:9]), savgol_filter(values[:9], 9, 4))  # short series: window shrinks


def test_plot_and_table(sweep, tmp_path):
    root, _ = sweep
    grouped = group_runs(scan(root).runs)
    out = plot_figure(grouped["figX"], tmp_path / "figs" / "figX.png", "figX")
    assert out.stat().st_size > 10_000
    md = table(grouped["figX"], threshold=5.0)
    pal = next(line for line in md.splitlines() if line.startswith("| pal"))
    # final returns 15, 16, 17 -> mean 16 [15, 17]; AUC of a line = its midpoint: (-20 + 15) / 2 + 1 = -1.5
    assert "16.00 [15.00, 17.00]" in pal and "| -1.50 |" in pal


def test_partial_and_empty_sweeps(tmp_path, sweep):
    root, _ = sweep
    (root / "9" / ".hydra").mkdir(parents=True)
    (root / "9" / ".hydra" / "config.yaml").write_text("{}")
    (root / "8").mkdir()
    (root / "8" / ".hydra").mkdir()
    (root / "8" / ".hydra" / "config.yaml").write_text("{}")
    (root / "8" / "FAILED.txt").write_text("ConfigError: boom\n\ntrace")
    found = scan(root)
    assert len(found.runs) == 6 and found.missing == [root / "9"] and found.failed == [(root / "8", "ConfigError: boom")]
    proc = subprocess.run([sys.executable, "-m", "qtopt_torchrl.analysis", "plot", str(root), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0 and "unfinished run" in proc.stderr and "failed run" in proc.stderr
    assert (tmp_path / "o" / "figX.png").is_file()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match="no finished run"):
        scan(empty)


def test_reduced_budget_is_labelled(tmp_path):
    _fake_run(tmp_path / "a", "vanilla", 1, np.zeros(len(FRAMES)), scale=0.1)
    from qtopt_torchrl.analysis.curves import budget_note

    assert "frames_scale=0.1" in budget_note(scan(tmp_path).runs) and "reduced budget" in budget_note(scan(tmp_path).runs)


@pytest.mark.parametrize("experiment", sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml")))
def test_every_experiment_composes(experiment):
    from qtopt_torchrl.config import validate

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"experiment={experiment}", "frames_scale=0.5"])
    assert cfg.experiment_name == experiment and isinstance(cfg.total_frames, int) and cfg.total_frames > 0
    assert "#" not in str(cfg.data.get("offline_path"))
    text = (ROOT / "conf" / "experiment" / f"{experiment}.yaml").read_text()
    assert text.startswith("# @package _global_\n# Figure") and "Run: python run.py -m experiment=" in text
    if cfg.data.mode == "online":
        validate(cfg)


def test_tiny_multirun_through_the_joblib_launcher(tmp_path):
    sweep_dir = tmp_path / "sweep"
    cmd = [
        sys.executable, str(ROOT / "run.py"), "-m", "experiment=fig5_pal", "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2", "hydra.sweeper.params.seed=1", 'hydra.sweeper.params.data="online,mixed"',
        'hydra.sweeper.params.variant="pal,vanilla"', f"data.offline_path={tmp_path / 'no-such-dataset'}",
        "frames_scale=0.001", "batch_size=32", "agent.hidden_sizes=[32,32]", "cem.num_samples=16", "cem.num_elites=4",
        "data.warmup_frames=150", "eval.interval_frames=150", "eval.episodes=2", "eval.final_episodes=2",
        "checkpoint.interval_frames=1000", "replay.capacity=5000", "training.updates_per_rollout=8",
        "logging.progress=false", "threads=1", f"hydra.sweep.dir={sweep_dir}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd="/", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # The two mixed jobs fail (no dataset) without stopping the two online ones; the report lists them.
    assert "4 jobs, 2 failed" in proc.stderr and proc.stderr.count("FAILED") == 2
    found = scan(sweep_dir)
    assert len(found.runs) == 2 and len(found.failed) == 2
    assert all("does not exist" in error for _, error in found.failed)
    assert set(group_runs(found.runs)["fig5_pal"]) == {"pal", "vanilla"}
