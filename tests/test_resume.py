"""What a resume may and may not do: another config is refused, a finished run is left alone, a damaged
checkpoint is refused (by resume and by evaluate), a run killed before its first checkpoint starts again,
and no checkpoint of a diverged state or onto a full disk is ever written."""
import csv
import json
import os
import shutil
import subprocess
import sys

import pytest
import torch

from qtopt_torchrl.errors import ConfigError

from test_end_to_end import ROOT, TINY, _rows, _run


def _tree(path):
    return {p: p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _evaluate(*args):
    cmd = [sys.executable, "-m", "qtopt_torchrl.evaluate", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)


def _error_line(proc):
    """The one line a refusal prints (and that there is no traceback)."""
    lines = proc.stderr.strip().splitlines()
    assert not any("Traceback" in line for line in lines), proc.stderr[-3000:]
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1, proc.stderr[-3000:]
    return errors[0]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished tiny run: 600 frames, checkpoints at 300 and 600, a 2-episode final evaluation."""
    run_dir = tmp_path_factory.mktemp("resume") / "run"
    proc = _run(run_dir, "total_frames=600", "eval.final_episodes=2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    return run_dir


@pytest.fixture
def run_copy(finished_run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(finished_run, copy)
    return copy


@pytest.mark.parametrize(
    "override, expected",
    [
        ("agent=q2r_opt", "agent.critic='qr' (the run: 'mlp'); agent.name='q2r_opt' (the run: 'qtopt')"),
        ("optim.lr=0.001", "optim.lr=0.001 (the run: 0.00073)"),
        ("batch_size=64", "batch_size=64 (the run: 32)"),
        ("agent.hidden_sizes=[64,64]", "agent.hidden_sizes=[64, 64] (the run: [32, 32])"),
        ("replay=per", "replay.name='per' (the run: 'uniform')"),
        ("replay.capacity=6000", "replay.capacity=6000 (the run: 5000)"),
    ],
)
def test_resume_refuses_another_config_and_changes_nothing(run_copy, override, expected):
    before = _tree(run_copy)
    proc = _run(run_copy, "total_frames=900", "eval.final_episodes=2", "resume=true", override)
    assert proc.returncode == 2
    line = _error_line(proc)
    assert line.startswith(f"error: resume=true with a config that differs from the run's in {run_copy}: ")
    assert expected in line and "total_frames" in line  # (the keys that may change are named)
    assert _tree(run_copy) == before  # .hydra/ and run.log included: nothing was loaded or written


def test_resuming_a_finished_run_says_so_and_changes_nothing(run_copy):
    before = _tree(run_copy)
    proc = _run(run_copy, "total_frames=600", "eval.final_episodes=2", "resume=true")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "is a finished run" in proc.stderr and "nothing was changed" in proc.stderr
    assert _tree(run_copy) == before


def _flip(path):
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize(
    "damage, message",
    [
        ("flip state.pt", "state.pt does not match its SHA-256 in manifest.json: it is corrupted"),
        ("truncate observations", "data_buffer/storage/observation.memmap has 100 bytes, the manifest says"),
        ("overwrite rewards", "data_buffer/storage/next/reward.memmap does not match its SHA-256"),
        ("delete buffer meta.json", "is missing data_buffer/storage/meta.json: it is incomplete"),
        ("delete manifest", "has no manifest.json"),
        ("empty file list", "manifest.json lists no valid files"),
    ],
)
def test_damaged_checkpoints_are_refused_by_resume_and_evaluate(run_copy, damage, message):
    checkpoint = run_copy / "checkpoint"
    storage = checkpoint / "data_buffer" / "storage"
    if damage == "flip state.pt":
        _flip(checkpoint / "state.pt")
    elif damage == "truncate observations":
        os.truncate(storage / "observation.memmap", 100)
    elif damage == "overwrite rewards":
        reward = storage / "next" / "reward.memmap"
        reward.write_bytes(b"\0" * reward.stat().st_size)
    elif damage == "delete buffer meta.json":
        (storage / "meta.json").unlink()
    elif damage == "delete manifest":
        (checkpoint / "manifest.json").unlink()
    elif damage == "empty file list":
        manifest = json.loads((checkpoint / "manifest.json").read_text())
        (checkpoint / "manifest.json").write_text(json.dumps({**manifest, "files": {}}))
    before = _tree(run_copy)
    proc = _run(run_copy, "total_frames=900", "eval.final_episodes=2", "resume=true")
    assert proc.returncode == 2
    line = _error_line(proc)
    assert line.startswith(f"error: checkpoint {checkpoint}") and message in line, line
    assert _tree(run_copy) == before
    proc = _evaluate(run_copy, "--episodes", 1)
    assert proc.returncode == 2 and message in _error_line(proc)


def test_a_run_killed_before_its_first_checkpoint_starts_again(run_copy):
    # What a kill before the first checkpoint leaves: config.yaml, eval.csv, TensorBoard, no checkpoint.
    shutil.rmtree(run_copy / "checkpoint")
    (run_copy / "final_eval.json").unlink()
    proc = _run(run_copy, "total_frames=600", "eval.final_episodes=2")
    assert proc.returncode == 2 and "it holds no checkpoint yet: it starts again from frame 0" in _error_line(proc)
    proc = _run(run_copy, "total_frames=600", "eval.final_episodes=2", "resume=true")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "holds no checkpoint yet: the run starts again from frame 0" in proc.stdout + proc.stderr  # (Hydra's log)
    assert [int(r["frames"]) for r in _rows(run_copy)] == [0, 300, 600]  # once each
    assert (run_copy / "checkpoint" / "manifest.json").is_file() and (run_copy / "final_eval.json").is_file()


def test_a_start_up_refusal_leaves_no_folder_behind(tmp_path):
    from test_datasets import _transitions

    from qtopt_torchrl.data.datasets import save_dataset

    assert _run(tmp_path / "bad", "optim.lr=abc").returncode == 2
    assert _run(tmp_path / "env", "env.id=NoSuchEnv-v0").returncode == 2
    # Found while building the trainer (after Hydra made the folder): a dataset whose bytes were altered.
    dataset = tmp_path / "ds"
    save_dataset(_transitions(), dataset, env_id="ReacherBulletEnv-v0")
    _flip(dataset / "transitions" / "observation.memmap")
    proc = _run(tmp_path / "mixed", "data=mixed", f"data.offline_path={dataset}")
    assert proc.returncode == 2 and "does not match its SHA-256" in _error_line(proc)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_dataset_problems_are_found_before_training(tmp_path):
    from test_datasets import _transitions

    from qtopt_torchrl.data.datasets import save_dataset

    (tmp_path / "taken").mkdir()
    proc = _run(tmp_path / "a", "data.save_dataset=true", f"data.dataset_path={tmp_path / 'taken'}")
    assert proc.returncode == 2 and _error_line(proc).startswith("error: data.dataset_path: ")
    (tmp_path / "file").write_text("")
    proc = _run(tmp_path / "b", "data.save_dataset=true", f"data.dataset_path={tmp_path / 'file' / 'ds'}")
    assert proc.returncode == 2 and "is not a writable directory" in _error_line(proc)
    small = tmp_path / "small"
    save_dataset(_transitions(20, episode=10), small, env_id="ReacherBulletEnv-v0")
    proc = _run(tmp_path / "c", "data=offline", f"data.offline_path={small}")  # batch_size=32 > 20
    assert proc.returncode == 2
    assert "data=offline with a dataset of 20 transitions" in _error_line(proc) and "batch_size=32" in proc.stderr
    # a missing dataset: the command that makes it names the run's env and its full budget
    proc = _run(tmp_path / "d", "data=mixed", "env=hopper", f"data.offline_path={tmp_path / 'none'}")
    assert proc.returncode == 2 and "python run.py env=hopper variant=vanilla total_frames=1000000 " \
        f"data.save_dataset=true data.dataset_path={tmp_path / 'none'}" in _error_line(proc)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "small", "taken"]


def test_a_resumed_run_replaces_the_dataset_it_saved_and_no_other(tmp_path):
    """A run that saved its dataset and is resumed to a larger budget saves over its own dataset (whole, at
    the new size); a resume whose dataset path holds another run's dataset is refused before training."""
    from qtopt_torchrl.data.datasets import load_dataset, read_manifest

    run, dataset = tmp_path / "run", tmp_path / "ds"
    proc = _run(run, "total_frames=300", "eval.final_episodes=0", "data.save_dataset=true", f"data.dataset_path={dataset}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert read_manifest(dataset)["num_transitions"] == 300
    proc = _run(run, "total_frames=600", "eval.final_episodes=0", "data.save_dataset=true",
                f"data.dataset_path={dataset}", "resume=true")
    assert proc.returncode == 0, proc.stderr[-2000:]
    manifest = read_manifest(dataset)
    assert manifest["num_transitions"] == 600 and manifest["frames_collected"] == 600
    assert load_dataset(dataset)[0].numel() == 600  # (its checksums hold)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "run"]  # (no ds.tmp or ds.old left)

    other, taken = tmp_path / "other", tmp_path / "taken"  # a run whose dataset path now holds another's dataset
    proc = _run(other, "total_frames=300", "eval.final_episodes=0", "seed=1", "data.save_dataset=true",
                f"data.dataset_path={taken}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    shutil.rmtree(taken)
    shutil.copytree(dataset, taken)
    before = _tree(taken)
    proc = _run(other, "total_frames=600", "eval.final_episodes=0", "seed=1", "data.save_dataset=true",
                f"data.dataset_path={taken}", "resume=true")
    assert proc.returncode == 2
    assert "already exists (not saved by this run)" in _error_line(proc)
    assert _tree(taken) == before


def test_evaluating_a_mixed_run_needs_no_dataset(tmp_path):
    from test_datasets import _transitions

    from qtopt_torchrl.data.datasets import save_dataset

    dataset = tmp_path / "ds"
    save_dataset(_transitions(), dataset, env_id="ReacherBulletEnv-v0")
    run_dir = tmp_path / "mixed"
    proc = _run(run_dir, "total_frames=300", "data=mixed", f"data.offline_path={dataset}", "eval.final_episodes=2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    shutil.rmtree(dataset)
    proc = _evaluate(run_dir, "--episodes", 2)
    assert proc.returncode == 0, proc.stderr[-2000:]
    final = json.loads((run_dir / "final_eval.json").read_text())
    assert json.loads(proc.stdout)["mean"] == pytest.approx(final["mean"])


# ------------------------------------------------------------------------ in-process checkpoint pieces
def _trainer(tmp_path, *overrides):
    from hydra import compose, initialize_config_dir

    from qtopt_torchrl.trainer import Trainer

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*TINY, "logging.tensorboard=false", "eval.final_episodes=0",
                                                      *overrides])
    return Trainer(cfg, tmp_path / "run")


def test_machine_json_records_the_numerics_and_a_resume_on_other_ones(tmp_path, monkeypatch, caplog):
    import logging

    import qtopt_torchrl.trainer as trainer_module
    from qtopt_torchrl.fast.scorers import scoring_dtype
    from qtopt_torchrl.machine import numerics, run_numerics

    def segments():
        return json.loads((tmp_path / "run" / "machine.json").read_text())["segments"]

    _trainer(tmp_path, "total_frames=300").train()
    here = "bf16" if scoring_dtype("auto", torch.device("cpu")) is torch.bfloat16 else "fp32"
    (first,) = segments()
    assert first["from_frame"] == 0 and first["cem_scoring"] == here and first["torch"] == torch.__version__
    assert first["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    _trainer(tmp_path, "total_frames=600", "resume=true").train()  # the same machine: still one segment
    assert segments() == [first]
    other = "fp32" if here == "bf16" else "bf16"
    real = trainer_module.describe_machine
    monkeypatch.setattr(trainer_module, "describe_machine", lambda *a: {**real(*a), "cem_scoring": other})
    with caplog.at_level(logging.WARNING):
        _trainer(tmp_path, "total_frames=900", "resume=true").train()
    assert f"resumes at frame 600 on a machine of other numerics (cem_scoring {here} -> {other})" in caplog.text
    assert [(s["from_frame"], s["cem_scoring"]) for s in segments()] == [(0, here), (600, other)]
    assert run_numerics(tmp_path / "run").startswith(here) and f" then {other}" in run_numerics(tmp_path / "run")
    monkeypatch.setattr(trainer_module, "describe_machine", real)
    _trainer(tmp_path / "again", "total_frames=300").train()  # a run from frame 0 starts its record afresh
    assert len(json.loads((tmp_path / "again" / "run" / "machine.json").read_text())["segments"]) == 1
    probe = subprocess.run([sys.executable, "-m", "qtopt_torchrl.machine"], capture_output=True, text=True, cwd=ROOT)
    assert probe.returncode == 0, probe.stderr[-2000:]
    assert numerics(json.loads(probe.stdout)) == numerics(first)  # `python -m qtopt_torchrl.machine`: what a run here records


def test_a_diverged_state_is_never_checkpointed(tmp_path):
    from qtopt_torchrl.trainer import TrainingDiverged

    trainer = _trainer(tmp_path, "total_frames=300")
    trainer.train()  # a finite checkpoint at frame 300
    before = _tree(trainer.run_dir / "checkpoint")
    with torch.no_grad():
        next(trainer.loss.parameters())[0, 0] = float("inf")
    with pytest.raises(TrainingDiverged) as err:
        trainer._checkpoint(0.0)
    message = str(err.value)
    assert "the parameters became non-finite" in message and "\n" not in message
    assert f"the last checkpoint ({trainer.run_dir / 'checkpoint'}, frame 300) is intact" in message
    assert _tree(trainer.run_dir / "checkpoint") == before and not (trainer.run_dir / "checkpoint.tmp").exists()


def test_a_q_estimate_beyond_the_bound_stops_the_run(tmp_path):
    from qtopt_torchrl.trainer import Q_BOUND_FACTOR, TrainingDiverged

    trainer = _trainer(tmp_path, "total_frames=300", "gamma=0.9")
    trainer.reward_max = 0.5  # the bound's scale is max(1, max |r|): 100 x 1 / (1 - 0.9) = 1000
    assert trainer.q_bound() == pytest.approx(Q_BOUND_FACTOR / (1 - 0.9))
    ok = torch.tensor([[0.1, 0.2], [999.0, -999.0], [5.0, 6.0]])
    trainer.guard.check(ok, first_update=10)
    with pytest.raises(TrainingDiverged, match=r"the mean Q estimate became -1001, beyond the bound .* at update 12"):
        trainer.guard.check(torch.tensor([[0.1, 0.2], [999.0, -1001.0], [5.0, 6.0]]), first_update=10)
    with pytest.raises(TrainingDiverged, match=r"the loss became nan at update 11 .*no checkpoint was written yet"):
        trainer.guard.check(torch.tensor([[float("nan"), 0.2], [1.0, 1.0], [5.0, 6.0]]), first_update=10)


def test_a_checkpoint_needs_room_and_leaves_nothing_half_written(tmp_path, monkeypatch):
    import qtopt_torchrl.checkpoint as checkpoint

    trainer = _trainer(tmp_path, "total_frames=300")
    trainer.train()
    ckpt = trainer.run_dir / "checkpoint"
    before = _tree(ckpt)
    real = shutil.disk_usage
    monkeypatch.setattr(checkpoint.shutil, "disk_usage", lambda p: real(p)._replace(free=1000))
    with pytest.raises(ConfigError, match=r"^no room for a checkpoint in .*: it needs about \d+ MiB and 0 MiB are free"):
        trainer._checkpoint(0.0)
    monkeypatch.setattr(checkpoint.shutil, "disk_usage", real)

    def no_space(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(checkpoint.torch, "save", no_space)
    with pytest.raises(ConfigError, match="No space left on device.*the last checkpoint .* is intact"):
        trainer._checkpoint(0.0)
    assert _tree(ckpt) == before and not (trainer.run_dir / "checkpoint.tmp").exists()


def test_checkpoints_hold_the_filled_rows_only_and_load_back(tmp_path):
    trainer = _trainer(tmp_path, "total_frames=300", "replay.capacity=500000")
    trainer.train()
    folder = trainer.run_dir / "checkpoint" / "data_buffer"
    size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
    assert size < 1_000_000  # 300 transitions, not 500,000 rows of zeros (47 MB)
    resumed = _trainer(tmp_path, "total_frames=450", "replay.capacity=500000", "resume=true")
    resumed._resume()
    assert len(resumed.data_buffer) == 300
    original = trainer.data_buffer.storage[:300]
    again = resumed.data_buffer.storage[:300]
    for key in original.keys(True, True):
        assert torch.equal(original[key], again[key]), key


def test_a_slow_run_checkpoints_every_interval_minutes(tmp_path, monkeypatch):
    import time as real_time

    import qtopt_torchrl.checkpoint as checkpoint_module
    import qtopt_torchrl.trainer as trainer_module

    class Clock:  # the trainer's clock, a minute per reading: every interval_minutes=5 falls due
        def __getattr__(self, name):
            return getattr(real_time, name)

        def __init__(self):
            self.now = 0.0

        def perf_counter(self):
            self.now += 60.0
            return self.now

    frames = []
    real = checkpoint_module.save_checkpoint
    monkeypatch.setattr(checkpoint_module, "save_checkpoint",
                        lambda run_dir, state, buffers: frames.append(state["counters"]["frames"]) or real(run_dir, state, buffers))
    monkeypatch.setattr(trainer_module, "time", Clock())
    _trainer(tmp_path, "total_frames=600", "checkpoint.interval_frames=100000", "checkpoint.interval_minutes=5").train()
    assert len(frames) > 3 and frames[-1] == 600 and frames[0] < 300  # on time, long before any interval_frames
    frames.clear()
    _trainer(tmp_path / "b", "total_frames=600", "checkpoint.interval_frames=100000",
             "checkpoint.interval_minutes=null").train()
    assert frames == [600]


def test_eval_csv_is_rewritten_atomically_without_a_torn_row(tmp_path, monkeypatch):
    trainer = _trainer(tmp_path, "total_frames=300")
    trainer.train()
    path = trainer.run_dir / "eval.csv"
    with path.open("a") as f:
        f.write("6")  # a row cut short by a kill
    text = path.read_text()
    monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError("killed")))
    with pytest.raises(OSError):
        trainer.evaluations.table.truncate(300)
    assert path.read_text() == text  # a kill mid-rewrite leaves the old file whole
    monkeypatch.undo()
    trainer.evaluations.table.truncate(300)
    with path.open() as f:
        assert [r["frames"] for r in csv.DictReader(f)] == ["0", "300"]


def test_a_checkpoint_of_the_trainer_that_stepped_its_envs_itself_resumes_exactly(tmp_path):
    """Checkpoints written before ``data.collection`` hold the carried tensordict alone (``envs["carry"]``, without
    the collector's counters and trajectory ids): resumed mid-episode, such a run goes on as from its own state."""
    from qtopt_torchrl.manifest import MANIFEST, list_files

    run, old = tmp_path / "run", tmp_path / "old"
    assert _run(run, "total_frames=500").returncode == 0  # (it ends 50 steps into its fourth 150-step episode)
    shutil.copytree(run, old)
    state = torch.load(old / "checkpoint" / "state.pt", weights_only=False)
    carrier = state["envs"].pop("collector")["carrier"]
    state["envs"]["carry"] = carrier.exclude("collector")
    assert int(carrier["step_count"].max()) == 50
    torch.save(state, old / "checkpoint" / "state.pt")
    manifest = json.loads((old / "checkpoint" / MANIFEST).read_text())
    manifest["files"] = {name: meta for name, meta in list_files(old / "checkpoint").items() if name != MANIFEST}
    (old / "checkpoint" / MANIFEST).write_text(json.dumps(manifest))
    for run_dir in (run, old):
        proc = _run(run_dir, "total_frames=800", "resume=true")
        assert proc.returncode == 0, proc.stderr[-2000:]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]
    assert [int(r["frames"]) for r in _rows(old)] == [0, 300, 500, 600, 800]
    assert strip(_rows(old)) == strip(_rows(run))
    assert (old / "final_eval.json").read_text() == (run / "final_eval.json").read_text()
