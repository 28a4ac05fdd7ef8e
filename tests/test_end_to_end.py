"""The real entry point with tiny budgets: outputs, checkpoint, resume, reproducibility, bad input."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "batch_size=32", "agent.hidden_sizes=[32,32]", "cem.num_samples=16", "cem.num_elites=4",
    "data.warmup_frames=300", "eval.interval_frames=300", "eval.episodes=2",
    "checkpoint.interval_frames=300", "replay.capacity=5000", "training.updates_per_rollout=8",
    "logging.progress=false", "threads=1", "eval.final_episodes=3", "collector.num_envs=1",
]


def _run(run_dir, *overrides):
    cmd = [sys.executable, str(ROOT / "run.py"), f"hydra.run.dir={run_dir}", *TINY, *overrides]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    return subprocess.run(cmd, capture_output=True, text=True, cwd="/", env=env, timeout=900)  # (a hang guard: a tiny
    # Ray run took over 300 s on a loaded AVX2 machine)


def _rows(run_dir):
    with open(Path(run_dir) / "eval.csv") as f:
        return list(csv.DictReader(f))


def test_smoke_run_writes_outputs_and_resumes(tmp_path):
    run_dir = tmp_path / "run"
    proc = _run(run_dir, "total_frames=600")  # four Reacher episodes
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = _rows(run_dir)
    assert list(rows[0]) == [
        "frames", "updates", "wall_time_s", "return_mean", "return_std", "reward_per_step",
        "episode_length", "train_return", "train_episodes",
    ]
    assert [int(r["frames"]) for r in rows] == [0, 300, 600]
    assert [int(r["train_episodes"]) for r in rows] == [0, 2, 4]
    # Training starts once the 300 warm-up frames are in: rollouts 2, 3 and 4, 8 updates each.
    assert int(rows[-1]["updates"]) == 3 * 8
    assert all(float(r["episode_length"]) == 150 for r in rows)
    assert (run_dir / "checkpoint" / "state.pt").is_file()
    assert (run_dir / "config.yaml").is_file() and any((run_dir / "tensorboard").rglob("events.*"))
    state = torch.load(run_dir / "checkpoint" / "state.pt", weights_only=False)
    assert state["counters"]["frames"] == 600 and state["counters"]["updates"] == 24
    # It ends by saying what it did and where its results are; run.log holds the run's log.
    final = json.loads((run_dir / "final_eval.json").read_text())
    summary = proc.stdout[proc.stdout.index("Done: tuned qtopt on ReacherBulletEnv-v0, seed 133156"):]
    assert "600 frames, 4 training rollouts of 150 frames, 24 updates in " in summary  # (recipe=tuned)
    assert f"final evaluation (3 deterministic episodes, seed 153156): {final['mean']:.2f} +- {final['stderr']:.2f}" in summary
    for name in ("eval.csv", "final_eval.json", "config.yaml", "machine.json", "checkpoint/", "tensorboard/", "run.log"):
        assert f"    {name}" in summary, name
    assert f"results in {run_dir}/" in summary
    log = (run_dir / "run.log").read_text()
    assert "evaluation at frame 600: return" in log and "Done: tuned qtopt" in log

    # Killed in the final evaluation (after the last checkpoint): resuming collects nothing more, evaluates.
    before = _rows(run_dir)
    (run_dir / "final_eval.json").unlink()
    proc = _run(run_dir, "total_frames=600", "resume=true")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert _rows(run_dir) == before  # (its last evaluation, at 600, is not repeated)
    final = json.loads((run_dir / "final_eval.json").read_text())
    assert (final["frames"], final["updates"]) == (600, 24)

    proc = _run(run_dir, "total_frames=900", "resume=true")
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = _rows(run_dir)
    assert [int(r["frames"]) for r in rows] == [0, 300, 600, 900]
    assert int(rows[-1]["updates"]) == 24 + 2 * 8  # counters continue from the checkpoint
    assert float(rows[-1]["wall_time_s"]) > float(rows[2]["wall_time_s"])
    assert "total_frames: 900" in (run_dir / "config.yaml").read_text()  # the budget the run now has


@pytest.mark.parametrize("num_envs, kill_after, extra", [
    (2, 0.0, ()), (1, 1.5, ()),
    # the lean recipe's target search remembers an action per transition: the checkpoint holds that too (its first
    # checkpoint comes after the first updates, at 460 frames: 2 envs' rollouts of 150 frames end at 300)
    (2, 0.0, ("recipe=lean", "training.updates_per_rollout=8", "checkpoint.interval_frames=460")),
    # and lean_proposal's its proposal's parameters and Adam moments (acting starts at the proposal, and each target
    # steps it): the same first checkpoint
    (2, 0.0, ("recipe=lean_proposal", "training.updates_per_rollout=8", "checkpoint.interval_frames=460")),
], ids=["2envs", "1env-later", "lean", "proposal"])
def test_a_run_killed_at_any_moment_and_resumed_is_the_uninterrupted_run(tmp_path, num_envs, kill_after, extra):
    """SIGKILL once the first checkpoint exists (mid-episode: episodes are 150 frames, checkpoints every 230),
    at once or a little later, then ``resume=true``: the same ``eval.csv`` (but wall time) and ``final_eval.json``."""
    import signal
    import time

    common = [f"collector.num_envs={num_envs}", "total_frames=900", "eval.interval_frames=100",
              "checkpoint.interval_frames=230", "data.warmup_frames=100", "logging.tensorboard=false", *extra]
    full = _run(tmp_path / "full", *common)
    assert full.returncode == 0
    if extra:  # the default variant trained by another recipe: its summary says which
        assert f"Done: tuned qtopt ({extra[0]}) on ReacherBulletEnv-v0" in full.stdout
    cmd = [sys.executable, str(ROOT / "run.py"), f"hydra.run.dir={tmp_path / 'killed'}", *TINY, *common]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd="/", env=env)
    deadline = time.monotonic() + 300
    while not (tmp_path / "killed" / "checkpoint" / "state.pt").exists() and proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    time.sleep(kill_after)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "killed" / "final_eval.json").exists()  # it died part-way
    resumed = _run(tmp_path / "killed", *common, "resume=true")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]
    assert strip(_rows(tmp_path / "killed")) == strip(_rows(tmp_path / "full"))
    assert (tmp_path / "killed" / "final_eval.json").read_text() == (tmp_path / "full" / "final_eval.json").read_text()


def test_bad_input_stops_with_one_line(tmp_path):
    proc = _run(tmp_path / "bad", "cem.num_elites=99")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == (
        "error: cem.num_elites (99) must not exceed cem.num_samples (16)"  # (CEMConfig's own check)
    )
    proc = _run(tmp_path / "bad_env", "env.id=NoSuchEnv-v0")
    assert proc.returncode == 2 and "unknown env id 'NoSuchEnv-v0'" in proc.stderr
    proc = _run(tmp_path / "nothing", "resume=true")
    assert proc.returncode == 2 and "holds no checkpoint" in proc.stderr


def test_a_new_run_never_overwrites_an_existing_one(tmp_path):
    run_dir = tmp_path / "run"
    assert _run(run_dir, "total_frames=300").returncode == 0
    before = {p: p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}
    # Other overrides than the run's: Hydra would write them into .hydra/ if it got that far.
    proc = _run(run_dir, "total_frames=600", "seed=5")
    assert proc.returncode == 2 and "already holds a run: pass resume=true" in proc.stderr
    assert {p: p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()} == before  # .hydra/ and run.log too


def test_same_seed_same_numbers(tmp_path):
    from hydra import compose, initialize_config_dir

    from qtopt_torchrl.trainer import Trainer

    def run(name, seed):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose(config_name="config", overrides=[*TINY, "total_frames=600", f"seed={seed}", "logging.tensorboard=false"])
        Trainer(cfg, tmp_path / name).train()
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in _rows(tmp_path / name)]

    first, second, other = run("a", 1), run("b", 1), run("c", 2)
    assert first == second
    assert first != other


@pytest.mark.parametrize("overrides", [["optim.lr=1e9"], ["optim.lr=1e30", "optim.max_grad_norm=null"]])
def test_divergence_stops_with_one_line_and_keeps_the_checkpoint(tmp_path, overrides):
    run_dir = tmp_path / "run"
    # lr 1e9 (clipped gradients) sends Q past the bound, 1e30 unclipped to NaN, within the first
    # rollout of updates; the warm-up checkpoint at 300 frames (before any update) must survive untouched.
    proc = _run(run_dir, "total_frames=1500", "data.warmup_frames=450", *overrides)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    last = lines[-1]
    assert last.startswith("error: training diverged: ") and " at update " in last and "(frame 450)" in last
    assert f"the last checkpoint ({run_dir / 'checkpoint'}, frame 300) is intact" in last
    assert not any("Traceback" in line for line in lines)
    state = torch.load(run_dir / "checkpoint" / "state.pt", weights_only=False)
    assert state["counters"]["frames"] == 300
    assert all(torch.isfinite(v).all() for v in state["loss"].values() if torch.is_tensor(v) and v.is_floating_point())
    assert not (run_dir / "final_eval.json").exists()
    assert [int(r["frames"]) for r in _rows(run_dir)] == [0, 300]  # no evaluation of the diverged critic


def test_batched_collection_steps_envs_together_at_the_papers_updates_per_frame(tmp_path):
    """``collector.num_envs=2``: the two envs' episodes (150 frames each) end together, and each is
    followed by ``updates_per_rollout`` updates; both reach the buffer and the training returns."""
    run_dir = tmp_path / "run"
    proc = _run(run_dir, "total_frames=600", "collector.num_envs=2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = _rows(run_dir)
    assert [(int(r["frames"]), int(r["updates"])) for r in rows] == [(0, 0), (300, 16), (600, 32)]
    assert rows[-1]["train_return"] not in ("", "nan")


def test_the_tuned_recipes_fixed_rollouts_are_reachers_episodes(tmp_path):
    """recipe=tuned counts rollouts of 150 frames of each env (one update per frame on every env); on Reacher,
    whose episodes are 150 frames, that is the per-episode schedule the issue-20 runs trained with, step for step."""
    rows = {}
    for frames in ("150", "null"):
        run_dir = tmp_path / frames
        proc = _run(run_dir, "recipe=tuned", "total_frames=900", "collector.num_envs=2", f"data.rollout_frames={frames}",
                    "data.warmup_frames=300", "training.updates_per_rollout=8")
        assert proc.returncode == 0, proc.stderr[-2000:]
        rows[frames] = [(r["frames"], r["updates"], r["return_mean"]) for r in _rows(run_dir)]
    assert rows["150"] == rows["null"] and rows["150"][-1][:2] == ("900", str(8 * 2 * 3))  # 3 rollouts of 2 envs


def test_ctrl_c_stops_with_one_line_that_resumes(tmp_path):
    """SIGINT (Ctrl-C) once the first checkpoint exists: exit 130, no traceback, one line naming the frame, the intact
    checkpoint and the resume command, recorded in run.log; the printed command then finishes the run."""
    import shlex
    import signal
    import time

    run_dir = tmp_path / "run"
    # (2,700 frames after the first checkpoint: a loaded machine's scheduler must not let the run end before the signal)
    common = ["collector.num_envs=2", "total_frames=3000", "checkpoint.interval_frames=300", "logging.tensorboard=false"]
    cmd = [sys.executable, str(ROOT / "run.py"), f"hydra.run.dir={run_dir}", *TINY, *common]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    # started with SIGINT ignored, as a test runner's worker or a job runner may start it: the run still stops
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd="/", env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.monotonic() + 300
    while not (run_dir / "checkpoint" / "state.pt").exists() and proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before its first checkpoint was seen: nothing to interrupt"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("stopped (Ctrl-C) at frame ") and "is intact: resume with " in last, last
    assert "stopped (Ctrl-C) at frame" in (run_dir / "run.log").read_text()
    resume = shlex.split(last.split("resume with ", 1)[1])
    assert "resume=true" in resume and f"hydra.run.dir={run_dir}" in resume and "total_frames=3000" in resume
    done = subprocess.run(resume, capture_output=True, text=True, cwd="/", env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads((run_dir / "final_eval.json").read_text())["frames"] == 3000


def test_a_budget_inside_the_warm_up_warns_that_nothing_will_be_trained(tmp_path):
    proc = _run(tmp_path / "run", "total_frames=300", "data.warmup_frames=600", "eval.final_episodes=0")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "total_frames=300 ends inside the warm-up (data.warmup_frames=600 random frames): the run will make 0 " \
           "updates" in proc.stdout + proc.stderr  # (Hydra's console handler writes to stdout)
    assert "0 updates" in proc.stdout  # (the summary agrees)
