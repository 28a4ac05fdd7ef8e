"""Analysis on synthetic runs with known curves; experiments compose; a tiny multirun through the launcher."""
import csv
import json
import re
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


def _fake_run(path: Path, variant: str, seed: int, returns, scale=1.0, frames=FRAMES, env=("ReacherBulletEnv-v0", "reacher"),
              experiment="figX", budget=None, **extra):
    path.mkdir(parents=True)
    config = {"experiment_name": experiment, "variant_name": variant, "seed": seed, "frames_scale": scale,
              "total_frames": int(FRAMES[-1] if budget is None else budget), "env": {"id": env[0], "name": env[1]},
              "loss": {"name": "pal" if variant == "pal" else "huber"}, **extra}
    (path / "config.yaml").write_text(yaml.safe_dump(config))
    (path / ".hydra").mkdir()
    (path / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    with (path / "eval.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["frames", "updates", "wall_time_s", "return_mean", "return_std", "reward_per_step",
                         "episode_length", "train_return"])
        for frame, value in zip(frames, returns):
            writer.writerow([frame, frame // 5, frame / 100, value, 0, value / 150, 150, 0])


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
    # final returns 15, 16, 17 -> mean 16 [15, 17]; AUC of a line = its midpoint: (-20 + 15) / 2 + 1 = -1.5,
    # each seed's -2.5, -1.5, -0.5 (the range the verdicts compare)
    assert "16.00 [15.00, 17.00]" in pal and "| -1.50 [-2.50, -0.50] |" in pal
    # wall time at the last evaluation (frame / 100 s: 389.12 s) and updates (frame // 5) per second of it
    assert "| 6.5 min [6.5, 6.5] | 20.0 |" in pal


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
    assert (tmp_path / "o" / "figX_reacher_38.912k.png").is_file()  # the figure, its env and its budget
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match="no run"):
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
    # a dataset whose manifest is damaged: the sweep's check up front sees a dataset, each mixed job fails reading it
    broken = tmp_path / "broken-dataset"
    broken.mkdir()
    (broken / "manifest.json").write_text("{not json")
    cmd = [
        sys.executable, str(ROOT / "run.py"), "-m", "experiment=fig5_pal", "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2", "hydra.sweeper.params.seed=1", 'hydra.sweeper.params.data="online,mixed"',
        'hydra.sweeper.params.variant="pal,vanilla"', f"data.offline_path={broken}",
        "frames_scale=0.001", "batch_size=32", "agent.hidden_sizes=[32,32]", "cem.num_samples=16", "cem.num_elites=4",
        "data.warmup_frames=150", "eval.interval_frames=150", "eval.episodes=2", "eval.final_episodes=2",
        "checkpoint.interval_frames=1000", "replay.capacity=5000", "training.updates_per_rollout=8",
        "threads=1", f"hydra.sweep.dir={sweep_dir}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd="/", timeout=600)
    # The two mixed jobs fail (a damaged dataset) without stopping the two online ones; the report lists them,
    # and the sweep's exit status says that some failed.
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "4 jobs, 2 failed" in proc.stderr and proc.stderr.count("FAILED") == 2
    assert f"python -m qtopt_torchrl.analysis plot {sweep_dir}" in proc.stderr
    assert f"python -m qtopt_torchrl.analysis table {sweep_dir}" in proc.stderr
    # each job's progress bar says which job it is
    labels = set(re.findall(r"job \d: [\w-]+ seed 1", proc.stderr))
    assert {label.split(": ")[1] for label in labels} == {"reacher-qtopt-pal seed 1", "reacher-qtopt-vanilla seed 1"}, labels
    found = scan(sweep_dir)
    assert len(found.runs) == 2 and len(found.failed) == 2
    assert all(str(broken) in error and "manifest.json" in error for _, error in found.failed), found.failed
    assert set(group_runs(found.runs)["fig5_pal"]) == {"pal", "vanilla"}


def _drawn(monkeypatch):
    """Capture the matplotlib figures plot_figure saves, to read their titles, labels and legends."""
    from matplotlib.figure import Figure

    figures = []
    original = Figure.savefig

    def savefig(self, *args, **kwargs):
        figures.append(self)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return figures


def test_seeds_are_aggregated_by_frame_not_by_evaluation_index(tmp_path):
    """Seed 2 evaluated 8 frames later each time and skipped one evaluation: the mean is still taken at
    the same frames (linear curves: the interpolated values are exact)."""
    late = np.delete(FRAMES + 8, 5)
    _fake_run(tmp_path / "a", "vanilla", 1, FRAMES / 1000.0)
    _fake_run(tmp_path / "b", "vanilla", 2, late / 1000.0 + 10, frames=late)
    (runs,) = group_runs(scan(tmp_path).runs)["figX"].values()
    frames, mean, low, high = aggregate(runs)
    assert np.array_equal(frames, FRAMES[1:])  # the frames both runs span, at the fuller run's evaluations
    assert np.allclose(mean, frames / 1000.0 + 5) and np.allclose(high - low, 10)


def test_reward_per_step_metric_names_its_axis(tmp_path, sweep, monkeypatch):
    root, curves = sweep
    grouped = group_runs(scan(root).runs)["figX"]
    figures = _drawn(monkeypatch)
    plot_figure(grouped, tmp_path / "r.png", "figX", metric="reward_per_step")
    plot_figure(grouped, tmp_path / "ret.png", "figX")
    assert figures[0].axes[0].get_ylabel() == "reward per step (evaluation)"
    assert figures[1].axes[0].get_ylabel() == "evaluation return"
    _, mean, _, _ = aggregate(grouped["pal"], "reward_per_step")
    assert np.allclose(mean, np.stack([curves[("pal", s)] for s in (1, 2, 3)]).mean(0) / 150)
    assert "final reward per step" in table(grouped, None, metric="reward_per_step")
    proc = subprocess.run([sys.executable, "-m", "qtopt_torchrl.analysis", "plot", str(root), "--metric",
                           "reward_per_step", "--out", str(tmp_path / "o")], capture_output=True, text=True, cwd=ROOT,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "o" / "figX_reacher_38.912k_reward_per_step.png").is_file()


def test_one_file_per_env_and_budget_titled_and_captioned(tmp_path, monkeypatch):
    """fig5_pal on two envs at two scales: four figures, four files; the title is the paper's figure,
    the caption says what is averaged and how it is smoothed; the legend names only the variant."""
    for env in (("ReacherBulletEnv-v0", "reacher"), ("HopperBulletEnv-v0", "hopper")):
        for scale, budget in ((0.1, 30_000), (0.2, 60_000)):
            for variant in ("pal", "vanilla"):
                for seed in (1, 2):
                    _fake_run(tmp_path / "runs" / f"{env[1]}-{scale}-{variant}-{seed}", variant, seed,
                              np.zeros(len(FRAMES)) + seed, scale=scale, env=env, experiment="fig5_pal", budget=budget,
                              frames=np.linspace(0, budget, len(FRAMES)).astype(int))
    grouped = group_runs(scan(tmp_path / "runs").runs)
    assert sorted(grouped) == ["fig5_pal [hopper, 30k]", "fig5_pal [hopper, 60k]", "fig5_pal [reacher, 30k]",
                               "fig5_pal [reacher, 60k]"]
    assert all(set(curves) == {"pal", "vanilla"} for curves in grouped.values())  # loss.name follows the variant
    with pytest.raises(ConfigError, match="one plot per env"):
        plot_figure({k: v for c in grouped.values() for k, v in c.items()} | {"other": grouped["fig5_pal [hopper, 30k]"]["pal"]},
                    tmp_path / "x.png", "fig5_pal")
    figures = _drawn(monkeypatch)
    proc_out = tmp_path / "out"
    from qtopt_torchrl.analysis.__main__ import main

    main(["plot", str(tmp_path / "runs"), "--out", str(proc_out)])
    assert sorted(p.name for p in proc_out.iterdir()) == [
        "fig5_pal_hopper_s0.1_30k.png", "fig5_pal_hopper_s0.2_60k.png",
        "fig5_pal_reacher_s0.1_30k.png", "fig5_pal_reacher_s0.2_60k.png",
    ]
    fig = figures[0]
    ax = fig.axes[0]
    assert ax.get_title().startswith("Fig. 5: PAL, PER and vanilla QT-Opt\nHopperBulletEnv-v0, frames_scale=0.1: 30k")
    captions = " ".join(t.get_text() for t in fig.texts)
    assert "Mean over 2 seeds, min-max band, Savitzky-Golay (15, 4)" in captions and "Reduced budget" in captions
    legend = ax.get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["pal (2 seeds)", "vanilla (2 seeds)"]
    # each band is in the legend, in its curve's colour at a lower alpha
    from matplotlib.collections import PolyCollection

    bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
    lines = [line for line in ax.get_lines() if line.get_alpha() is None]
    assert len(bands) == 2 and all(b.get_alpha() < 0.5 for b in bands)
    assert [tuple(b.get_facecolor()[0][:3]) for b in bands] == [matplotlib_rgb(line.get_color()) for line in lines]
    # the legend shows each band: a patch of the band's colour and alpha under the curve's line
    patches = legend.legend_handles
    assert [tuple(p.get_facecolor()[:3]) for p in patches] == [matplotlib_rgb(line.get_color()) for line in lines]
    assert all(p.get_alpha() == b.get_alpha() for p, b in zip(patches, bands))


def matplotlib_rgb(colour):
    from matplotlib.colors import to_rgb

    return tuple(to_rgb(colour))


def test_legend_names_only_what_differs(tmp_path):
    """Curves that differ in target.tau alone are labelled by it, short; the shared variant is left out."""
    for tau in (0.005, 0.01):
        for seed in (1, 2):
            _fake_run(tmp_path / f"{tau}-{seed}", "vanilla", seed, np.zeros(len(FRAMES)), target={"tau": tau, "lag": 100})
    assert set(group_runs(scan(tmp_path).runs)["figX"]) == {"tau=0.005", "tau=0.01"}


def test_a_ray_run_is_labelled_by_its_placement_not_by_what_its_placement_changes(tmp_path):
    """A Ray run differs from the one-process runs in distributed.name and in what Ray sets with it (one env per
    collector): the legend names the placement."""
    for seed in (1, 2):
        _fake_run(tmp_path / f"one-{seed}", "vanilla", seed, np.zeros(len(FRAMES)),
                  distributed={"name": "none"}, collector={"num_envs": 8})
    _fake_run(tmp_path / "ray-1", "vanilla", 1, np.zeros(len(FRAMES)), distributed={"name": "ray", "num_collectors": 2},
              collector={"num_envs": 1})
    assert set(group_runs(scan(tmp_path).runs)["figX"]) == {"one process", "ray"}


def test_table_carries_the_reduced_budget_caveat(tmp_path):
    _fake_run(tmp_path / "a", "vanilla", 1, np.zeros(len(FRAMES)), scale=0.1)
    md = table(group_runs(scan(tmp_path).runs)["figX"], None)
    assert "Reduced budget (frames_scale=0.1" in md and "not the paper's" in md
    _fake_run(tmp_path / "full" / "b", "vanilla", 1, np.zeros(len(FRAMES)))
    assert "Reduced budget" not in table(group_runs(scan(tmp_path / "full").runs)["figX"], None)


def _machine(path: Path, *segments):
    (path / "machine.json").write_text(json.dumps({"segments": [
        {"from_frame": frame, "cem_scoring": scoring, "fused_kernel": scoring == "bf16", "cpu_capability": simd,
         "torch": "2.14.1"} for frame, scoring, simd in segments]}))


def test_a_table_says_when_its_runs_scored_the_cem_in_different_precisions(tmp_path):
    for seed in (1, 2):
        _fake_run(tmp_path / f"v{seed}", "vanilla", seed, np.zeros(len(FRAMES)))
        _fake_run(tmp_path / f"p{seed}", "pal", seed, np.zeros(len(FRAMES)))
        _machine(tmp_path / f"v{seed}", (0, "bf16", "AVX512"))
    _machine(tmp_path / "p1", (0, "bf16", "AVX512"))
    _machine(tmp_path / "p2", (0, "bf16", "AVX512"))
    assert "Mixed numerics" not in table(group_runs(scan(tmp_path).runs)["figX"], None)
    _machine(tmp_path / "p2", (0, "fp32", "AVX2"))  # one seed of one curve on the other machine
    md = table(group_runs(scan(tmp_path).runs)["figX"], None)
    assert "Mixed numerics" in md
    note = md.split("Mixed numerics")[1]
    assert "bf16+AMX (AVX512): pal seed 1, vanilla seed 1, vanilla seed 2; fp32 (AVX2): pal seed 2" in note
    _machine(tmp_path / "p2", (0, "bf16", "AVX512"), (6144, "fp32", "AVX2"))  # resumed on the other machine
    note = table(group_runs(scan(tmp_path).runs)["figX"], None).split("Mixed numerics")[1]
    assert "bf16+AMX (AVX512) then fp32 (AVX2): pal seed 2" in note
    (tmp_path / "p2" / "machine.json").unlink()  # a run from before machine.json: unknown, not assumed alike
    note = table(group_runs(scan(tmp_path).runs)["figX"], None).split("Mixed numerics")[1]
    assert "not recorded (machine.json missing): pal seed 2" in note


def test_unfinished_runs_stand_apart_and_a_seed_counts_once(tmp_path, sweep):
    root, _ = sweep
    # a run still going: evaluated to half its budget, no final_eval.json
    _fake_run(root / "10", "pal", 4, np.zeros(10), frames=FRAMES[:10])
    # the same seed as run 3 (pal, seed 1) again, finished: a rerun, not a fourth seed
    _fake_run(root / "11", "pal", 1, np.full(len(FRAMES), 100.0))
    found = scan(root)
    assert [r.path for r in found.unfinished] == [root / "10"] and root / "10" not in {r.path for r in found.runs}
    duplicates = []
    grouped = group_runs(found.runs + found.unfinished, duplicates)["figX"]
    assert {k: len(v) for k, v in grouped.items()} == {"vanilla": 3, "pal": 3, "pal (unfinished)": 1}
    assert [(kept.path.name, dropped.path.name) for kept, dropped in duplicates] == [("11", "3")]
    proc = subprocess.run([sys.executable, "-m", "qtopt_torchrl.analysis", "table", str(root)], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "unfinished run (evaluated to 18432 of 38912 frames" in proc.stderr and "duplicate seed 1" in proc.stderr
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| ")]
    assert any(row.startswith("| pal | 3 |") for row in rows) and not any("unfinished" in row for row in rows)


def _claim_sweep(root: Path, finals_a, finals_b):
    """Two curves, 'a' and 'b', whose seeds end at the given final values (straight lines from -20)."""
    for name, finals in (("a", finals_a), ("b", finals_b)):
        for seed, final in enumerate(finals):
            _fake_run(root / f"{name}{seed}", name, seed, np.linspace(-20, final, len(FRAMES)))
    return group_runs(scan(root).runs)["figX"]


@pytest.mark.parametrize(
    ("finals_a", "finals_b", "claim", "verdict"),
    [
        ([5, 6, 7], [1, 2, 3], "a > b", "confirmed"),        # every seed of a above every seed of b
        ([1, 2, 3], [5, 6, 7], "a > b", "refuted"),          # every seed of a below
        ([1, 5, 7], [2, 3, 4], "a > b", "not distinguishable"),  # the ranges overlap
        ([1, 5, 7], [2, 3, 4], "a ~ b", "not refuted"),      # overlapping ranges: no refutation, no evidence of equality
        ([5, 6, 7], [1, 2, 3], "a ~ b", "not refuted"),      # ... nor where a is better
        ([1, 2, 3], [5, 6, 7], "a ~ b", "refuted"),          # below on every seed
        ([5], [1], "a > b", "not distinguishable"),         # one seed a side: a separation by chance half the time
        ([1], [5], "a ~ b", "not distinguishable"),         # (so it can refute nothing: nor confirm)
        ([5], [1], "a ~ b", "not distinguishable"),
        ([1, 2], [5, 6, 7], "a ~ b", "not distinguishable"),  # below on every seed, but p = 1/10
        ([5, 6], [1, 2, 3], "a > b", "not distinguishable"),  # 2 against 3: p = 1/10
    ],
)
def test_a_claim_is_decided_by_the_seed_ranges(tmp_path, finals_a, finals_b, claim, verdict):
    from qtopt_torchrl.analysis.verdicts import judge, parse_claim

    curves = _claim_sweep(tmp_path, finals_a, finals_b)
    result = judge(parse_claim(claim + " final"), curves)
    assert result.verdict == verdict
    assert np.allclose(sorted(result.values_a), finals_a) and np.allclose(sorted(result.values_b), finals_b)
    assert ("too few seeds" in str(result)) == (len(finals_a) + len(finals_b) < 6)


def test_a_claim_on_the_area_under_the_curve(tmp_path):
    from qtopt_torchrl.analysis.verdicts import judge, parse_claim

    # same finals, but b rises late: a's straight lines have the larger area under the curve
    for seed, final in enumerate([5, 6, 7]):
        _fake_run(tmp_path / f"a{seed}", "a", seed, np.linspace(-20, final, len(FRAMES)))
        late = np.where(FRAMES < FRAMES[-1] * 0.8, -20.0, final)
        _fake_run(tmp_path / f"b{seed}", "b", seed, late)
    curves = group_runs(scan(tmp_path).runs)["figX"]
    assert judge(parse_claim("a > b final"), curves).verdict == "not distinguishable"
    result = judge(parse_claim("a > b auc"), curves)
    # a line from -20 to f has area (f - 20) / 2 per frame: -7.5, -7, -6.5
    assert result.verdict == "confirmed" and np.allclose(sorted(result.values_a), [-7.5, -7.0, -6.5])


def test_claims_name_the_curves_they_compare(tmp_path):
    from qtopt_torchrl.analysis.verdicts import judge, parse_claim

    curves = _claim_sweep(tmp_path, [1, 2, 3], [1, 2, 3])
    with pytest.raises(ConfigError, match="no curve 'c'.*a, b"):
        judge(parse_claim("c > b final"), curves)
    # half a figure (one data mode, so its curves name none): the claim's mode is what is missing, not a measure
    with pytest.raises(ConfigError, match="no curve 'a mixed' .*holds no mixed runs.*its curves: a, b"):
        judge(parse_claim("a mixed > b mixed final"), curves)
    with pytest.raises(ConfigError, match="A > B|A ~ B"):
        parse_claim("a better than b")
    out = subprocess.run([sys.executable, "-m", "qtopt_torchrl.analysis", "compare", str(tmp_path), "a ~ b final"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "a ~ b (final): not refuted" in out.stdout


def test_a_subset_of_curves_under_another_figures_title(tmp_path, sweep, monkeypatch):
    """Fig. 4's Reacher panel is Fig. 5's PER and vanilla runs: --curves keeps those, --title names the figure."""
    root, _ = sweep
    out = subprocess.run([sys.executable, "-m", "qtopt_torchrl.analysis", "table", str(root), "--curves", "pal"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "| pal |" in out.stdout and "| vanilla |" not in out.stdout
    bad = subprocess.run([sys.executable, "-m", "qtopt_torchrl.analysis", "table", str(root), "--curves", "per"],
                         capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode != 0 and "no curve 'per'" in bad.stderr and "pal, vanilla" in bad.stderr
    plot = subprocess.run([sys.executable, "-m", "qtopt_torchrl.analysis", "plot", str(root), "--curves", "vanilla",
                           "--title", "fig4_per", "--out", str(tmp_path / "figs")], capture_output=True, text=True, cwd=ROOT)
    assert plot.returncode == 0, plot.stderr
    assert [p.name for p in (tmp_path / "figs").iterdir()] == ["fig4_per_reacher_38.912k.png"]  # (the fake budget: the last of FRAMES)


def test_curves_of_a_swept_size_list_in_numeric_order(tmp_path):
    """Fig. 2's training-buffer sizes: the table lists 256 before 1024 and 16384 last (not as strings sort)."""
    from qtopt_torchrl.analysis.curves import curve_order

    for size in (1024, 256, 16384, 4096):
        _fake_run(tmp_path / str(size), "vanilla", 0, np.zeros(len(FRAMES)), training={"buffer_size": size})
    md = table(group_runs(scan(tmp_path).runs)["figX"], None)
    rows = [line.split(" | ")[0] for line in md.splitlines()[2:] if line.startswith("| ")]  # (not the notes below)
    assert rows == ["| buffer_size=256", "| buffer_size=1024", "| buffer_size=4096", "| buffer_size=16384"]
    assert sorted(["sigma=0.05", "sigma=0.005", "sigma=0.01", "sigma=1e-3"], key=curve_order) == \
        ["sigma=1e-3", "sigma=0.005", "sigma=0.01", "sigma=0.05"]


def test_runs_of_several_directories_as_one_figure(tmp_path):
    """Fig. 6's vanilla curves are Fig. 5's runs: two directories under --title are one figure, whose claims
    compare curves of both; without --title two directories are refused (which figure would they be?)."""
    for s, seed in enumerate([1, 2, 3]):
        _fake_run(tmp_path / "fig6" / str(s), "q2r", seed, np.linspace(0, 10, len(FRAMES)) + s, experiment="fig6")
        _fake_run(tmp_path / "fig5" / str(s), "vanilla", seed, np.linspace(-5, 5, len(FRAMES)) + s, experiment="fig5")
        _fake_run(tmp_path / "fig5" / str(3 + s), "pal", seed, np.zeros(len(FRAMES)), experiment="fig5")
    dirs = [str(tmp_path / "fig6"), str(tmp_path / "fig5")]
    cli = [sys.executable, "-m", "qtopt_torchrl.analysis"]
    compare = subprocess.run([*cli, "compare", *dirs, "--title", "fig6", "q2r > vanilla auc", "vanilla > q2r final"],
                             capture_output=True, text=True, cwd=ROOT)
    assert compare.returncode == 0, compare.stderr
    assert "q2r > vanilla (auc): confirmed" in compare.stdout and "vanilla > q2r (final): refuted" in compare.stdout
    plot = subprocess.run([*cli, "plot", *dirs, "--title", "fig6", "--curves", "q2r,vanilla", "--out", str(tmp_path / "figs")],
                          capture_output=True, text=True, cwd=ROOT)
    assert plot.returncode == 0, plot.stderr
    assert "(6 runs, 2 curves)" in plot.stdout and [p.name for p in (tmp_path / "figs").iterdir()] == ["fig6_reacher_38.912k.png"]
    alone = subprocess.run([*cli, "table", *dirs], capture_output=True, text=True, cwd=ROOT)
    assert alone.returncode != 0 and "--title" in alone.stderr


def test_runs_of_a_longer_budget_cut_at_the_frames_of_a_shorter_one(tmp_path):
    """Fig. 3's noisy runs train 200k frames, the vanilla runs they are measured against (Fig. 5) 300k:
    ``--frames 200000`` judges both on the first 200k (the vanilla runs' curve there, not their later gains
    or their final evaluation at 300k); without it the two budgets are two figures and the claim is refused."""
    longer = np.arange(0, 2048 * 30, 2048)
    cut = FRAMES[-1]
    for s, seed in enumerate([1, 2, 3]):
        _fake_run(tmp_path / "fig3" / str(s), "noisy", seed, np.full(len(FRAMES), 1.0 + 0.1 * s), experiment="fig3")
        late = np.where(longer <= cut, 0.1 * s, 100.0)  # below noisy up to the cut, far above after it
        _fake_run(tmp_path / "fig5" / str(s), "vanilla", seed, late, frames=longer, budget=longer[-1], experiment="fig5")
        (tmp_path / "fig5" / str(s) / "final_eval.json").write_text('{"mean": 100.0, "mean_episode_length": 150}')
    dirs = [str(tmp_path / "fig3"), str(tmp_path / "fig5")]
    cli = [sys.executable, "-m", "qtopt_torchrl.analysis"]
    claims = ["vanilla > noisy auc", "noisy > vanilla final"]
    whole = subprocess.run([*cli, "compare", *dirs, "--title", "fig3", *claims], capture_output=True, text=True, cwd=ROOT)
    assert whole.returncode != 0 and "has both curves" in whole.stderr
    cut_run = subprocess.run([*cli, "compare", *dirs, "--title", "fig3", "--frames", str(cut), *claims],
                             capture_output=True, text=True, cwd=ROOT)
    assert cut_run.returncode == 0, cut_run.stderr
    assert "vanilla > noisy (auc): refuted" in cut_run.stdout and "noisy > vanilla (final): confirmed" in cut_run.stdout
    md = subprocess.run([*cli, "table", *dirs, "--title", "fig3", "--frames", str(cut)], capture_output=True, text=True, cwd=ROOT)
    assert md.returncode == 0, md.stderr
    vanilla = next(line for line in md.stdout.splitlines() if line.startswith("| vanilla |"))
    assert "0.10 [0.00, 0.20] (last eval)" in vanilla  # the curve at the cut, not final_eval.json's 100


def test_an_option_a_curve_does_not_set_stays_out_of_its_label(tmp_path):
    """Fig. 3's noisy runs beside Fig. 5's vanilla ones: the vanilla curve has no noise sigma (None), so its
    label is "vanilla", not "vanilla sigma_init=None"; the noisy curves still name theirs."""
    for s, sigma in enumerate([0.01, 0.05, None]):
        _fake_run(tmp_path / str(s), "vanilla" if sigma is None else "noisy", 1, np.zeros(len(FRAMES)),
                  exploration={"sigma_init": sigma})
    assert sorted(group_runs(scan(tmp_path).runs)["figX"]) == ["noisy sigma_init=0.01", "noisy sigma_init=0.05", "vanilla"]


def test_a_cut_leaves_a_run_that_stopped_before_it_unfinished(tmp_path):
    """``--frames`` with ``--unfinished``: a longer run still short of the cut is not counted as finished there."""
    from qtopt_torchrl.analysis.curves import cut_at, load_run

    _fake_run(tmp_path / "short", "vanilla", 1, np.zeros(5), frames=FRAMES[:5], budget=10 * FRAMES[-1])
    _fake_run(tmp_path / "past", "vanilla", 2, np.zeros(len(FRAMES)), budget=10 * FRAMES[-1])
    short, past = (cut_at(load_run(tmp_path / name), int(FRAMES[10])) for name in ("short", "past"))
    assert not short.finished and past.finished and len(past.frames) == 11 and past.final is None


def _lines(root: Path, name: str, curves, frames=FRAMES, seeds=(1, 2, 3)):
    for seed, returns in zip(seeds, curves):
        _fake_run(root / f"{name}{seed}", name, seed, returns, frames=frames)


def test_a_claim_on_how_early_a_curve_reaches_a_value(tmp_path):
    """Fig. 7's "PER starts the climb earlier": ``reach=0`` is the frame at which each seed's smoothed curve first
    reaches 0, fewer frames being ahead; a seed that never reaches it is behind every seed that does."""
    from qtopt_torchrl.analysis.verdicts import judge, parse_claim

    ramp = lambda start: np.arange(len(FRAMES)) - start + 0.5  # a line (smoothing keeps it) past 0 at eval `start`
    _lines(tmp_path, "a", [ramp(4), ramp(5), ramp(6)])
    _lines(tmp_path, "b", [ramp(8), ramp(9), np.full(len(FRAMES), -5.0)])  # the third never reaches 0
    curves = group_runs(scan(tmp_path).runs)["figX"]
    result = judge(parse_claim("a > b reach=0"), curves)
    assert result.verdict == "confirmed"
    assert sorted(result.values_a) == [FRAMES[4], FRAMES[5], FRAMES[6]]
    assert sorted(result.values_b) == [FRAMES[8], FRAMES[9], np.inf]
    assert judge(parse_claim("b > a reach=0"), curves).verdict == "refuted"
    assert "10.24k [8.192k, 12.288k]" in str(result) and "16.384k, 18.432k, never" in str(result)


def test_a_claim_on_how_steeply_a_curve_rises(tmp_path):
    """Fig. 7's "steeper" climb: ``rise=0:10`` is each seed's frames from its smoothed curve's first 0 to its
    first 10 (fewer: steeper), whenever it starts."""
    from qtopt_torchrl.analysis.verdicts import judge, parse_claim

    step, i = FRAMES[1], np.arange(len(FRAMES))
    steep = [5 * (i - s) + 0.5 for s in (8, 9, 10)]  # 0 to 10 in 2 evaluations
    slow = [2 * (i - s) + 0.5 for s in (2, 3, 4)]  # 0 to 10 in 5, but earlier
    _lines(tmp_path, "steep", steep)
    _lines(tmp_path, "slow", slow)
    curves = group_runs(scan(tmp_path).runs)["figX"]
    assert judge(parse_claim("slow > steep reach=0"), curves).verdict == "confirmed"
    rise = judge(parse_claim("steep > slow rise=0:10"), curves)
    assert rise.verdict == "confirmed" and rise.values_a == [2 * step] * 3 and rise.values_b == [5 * step] * 3


def test_a_claim_on_how_steady_a_curve_is(tmp_path):
    """Fig. 7's "noisy nets add instability": ``steady@F`` is each seed's mean change between consecutive
    evaluations from frame F on; the curve whose evaluations change less is ahead. Before F nothing counts."""
    from qtopt_torchrl.analysis.verdicts import judge, parse_claim

    zigzag = lambda amplitude: np.where(np.arange(len(FRAMES)) % 2 == 0, amplitude, -amplitude).astype(float)
    start = int(FRAMES[10])
    wild_early = lambda amplitude: np.where(FRAMES < start, 50 * zigzag(1.0), zigzag(amplitude))
    _lines(tmp_path, "calm", [wild_early(1.0), wild_early(1.5), wild_early(2.0)])
    _lines(tmp_path, "wild", [zigzag(3.0), zigzag(3.5), zigzag(4.0)])
    curves = group_runs(scan(tmp_path).runs)["figX"]
    result = judge(parse_claim(f"calm > wild steady@{start}"), curves)
    assert result.verdict == "confirmed"
    assert np.allclose(sorted(result.values_a), [2.0, 3.0, 4.0]) and np.allclose(sorted(result.values_b), [6.0, 7.0, 8.0])
    assert judge(parse_claim("calm > wild steady@0"), curves).verdict == "refuted"  # the early 100s count from 0


def test_a_claim_on_the_gain_of_one_pair_of_curves_over_another(tmp_path):
    """Fig. 7's "PER gives Q2R-Opt a bigger gain than QT-Opt": ``A - B > C - D auc`` compares each seed's gain of
    A over B (the same seed's runs) with each seed's gain of C over D. Paired by seed, the gains separate
    although the four curves' own ranges overlap."""
    from qtopt_torchrl.analysis.verdicts import judge, parse_claim

    level = {1: 0.0, 2: 5.0, 3: 10.0}  # seeds far apart: every curve's range overlaps every other's
    for name, gain in (("q2r_per", 1.0), ("q2r", 0.0), ("qtopt_per", 3.0), ("qtopt", 0.0)):
        _lines(tmp_path, name, [np.full(len(FRAMES), level[s] + gain + 0.1 * s) for s in (1, 2, 3)])
    curves = group_runs(scan(tmp_path).runs)["figX"]
    assert judge(parse_claim("qtopt_per > q2r_per auc"), curves).verdict == "not distinguishable"
    result = judge(parse_claim("q2r_per - q2r > qtopt_per - qtopt auc"), curves)
    assert result.verdict == "refuted"
    assert np.allclose(result.values_a, [1.0] * 3) and np.allclose(result.values_b, [3.0] * 3)
    assert judge(parse_claim("qtopt_per - qtopt > q2r_per - q2r final"), curves).verdict == "confirmed"
    out = subprocess.run([sys.executable, "-m", "qtopt_torchrl.analysis", "compare", str(tmp_path),
                          "q2r_per - q2r > qtopt_per - qtopt auc", "q2r > qtopt_per reach=5"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "q2r_per - q2r > qtopt_per - qtopt (auc): refuted" in out.stdout
    assert "q2r > qtopt_per (reach=5): not distinguishable" in out.stdout


def test_a_claim_names_a_measure_it_knows(tmp_path):
    from qtopt_torchrl.analysis.verdicts import judge, parse_claim

    for text in ("a > b reach=x", "a > b rise=10", "a > b rise=10:0", "a > b steady@", "a > b median"):
        with pytest.raises(ConfigError, match="final|auc|reach"):
            judge(parse_claim(text), _claim_sweep(tmp_path / text.replace(" ", "_"), [1, 2, 3], [1, 2, 3]))
    curves = _claim_sweep(tmp_path / "unpaired", [1, 2, 3], [1, 2, 3])
    with pytest.raises(ConfigError, match="no curve 'c'"):
        judge(parse_claim("a - c > a - b auc"), curves)


def test_a_gain_on_a_measure_where_fewer_frames_are_ahead(tmp_path):
    """``A - B > C - D reach=0``: the gain is the frames A saves over B (ahead: positive), so a pair whose first
    curve climbs 4 evaluations before its second has the bigger gain than a pair 1 evaluation apart."""
    from qtopt_torchrl.analysis.verdicts import judge, parse_claim

    line = lambda start: np.arange(len(FRAMES)) - start + 0.5  # past 0 at evaluation `start`
    for name, start in (("a", 4), ("b", 8), ("c", 6), ("d", 7)):
        _lines(tmp_path, name, [line(start + s) for s in (0, 1, 2)])
    curves = group_runs(scan(tmp_path).runs)["figX"]
    result = judge(parse_claim("a - b > c - d reach=0"), curves)
    assert result.verdict == "confirmed"
    assert result.values_a == [4 * FRAMES[1]] * 3 and result.values_b == [FRAMES[1]] * 3
    assert "lower is ahead" not in str(result)
