"""Faults a user meets (issue 40): a checkpoint write that fails (an injected error, a full tmpfs), damaged values in
a dataset, the divergence bound at gamma = 1 and its remedy, and the resume corner cases (the checkpoint after a
resume, a kill between the checkpoint's renames, a lowered budget, a checkpoint path that is a file)."""
import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest
import torch
from hydra import compose, initialize_config_dir

from qtopt_torchrl.checkpoint import find_checkpoint, save_checkpoint
from qtopt_torchrl.config import check_run
from qtopt_torchrl.data.datasets import load_dataset, save_dataset
from qtopt_torchrl.errors import ConfigError

from test_datasets import _transitions
from test_end_to_end import ROOT, TINY
from test_resume import _trainer, _tree


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, "logging.tensorboard=false", *overrides])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny run trained to its checkpoint at frame 300 (``test_resume._trainer``: no final evaluation)."""
    root = tmp_path_factory.mktemp("faults")
    trainer = _trainer(root, "total_frames=300")
    trainer.train()
    trainer.env.close()
    return root / "run"


# ----------------------------------------------------------------------------- checkpoint writes that fail
def test_a_checkpoint_write_that_raises_anything_stops_with_one_line_and_keeps_the_last(trained, tmp_path, monkeypatch):
    shutil.copytree(trained, tmp_path / "run")
    trainer = _trainer(tmp_path, "total_frames=600", "resume=true")
    trainer._resume()
    before = _tree(tmp_path / "run" / "checkpoint")

    def full(*args, **kwargs):  # what torch.from_file raises on a full disk (not an OSError)
        raise RuntimeError("unable to write to file </x/observation.memmap>: No space left on device (28)")

    monkeypatch.setattr(torch, "from_file", full)
    with pytest.raises(ConfigError) as err:
        trainer._checkpoint(0.0)
    message = str(err.value)
    assert "\n" not in message and "No space left on device" in message and "then resume=true" in message
    assert f"the last checkpoint ({tmp_path / 'run' / 'checkpoint'}, frame 300) is intact" in message
    assert _tree(tmp_path / "run" / "checkpoint") == before and not (tmp_path / "run" / "checkpoint.tmp").exists()
    trainer.env.close()
    trainer.eval_env.close()


FILL_A_TMPFS = """
import logging, shutil, sys
from pathlib import Path
import torch
from qtopt_torchrl import checkpoint
from qtopt_torchrl.data import make_data_buffer
from qtopt_torchrl.errors import ConfigError
from test_datasets import _transitions

logging.getLogger("torchrl").setLevel(logging.WARNING)  # (it logs every storage allocation at INFO)
run_dir = Path(sys.argv[1])
small, large = make_data_buffer(100, 4), make_data_buffer(100_000, 4)
small.extend(_transitions(100))
large.extend(_transitions(40_000))  # 40k x 85 bytes: 3.4 MB, more than the tmpfs holds
checkpoint.save_checkpoint(run_dir, {"counters": {"frames": 300}}, {"data_buffer": small})
# The disk fills after the free-space check: the check sees room, the write does not find it.
real = shutil.disk_usage
checkpoint.shutil.disk_usage = lambda p: real(p)._replace(free=1 << 40)
try:
    checkpoint.save_checkpoint(run_dir, {"counters": {"frames": 600}}, {"data_buffer": large})
except ConfigError as err:
    print("refused:", err)
"""


def test_a_disk_that_fills_during_the_checkpoint_write_stops_with_one_line(tmp_path):
    """On a real 3 MB tmpfs: a memory-mapped write onto it ends in SIGBUS (exit 135) unless its blocks are
    allocated first; run in a subprocess, so that a SIGBUS ends that process, not the tests."""
    mount = tmp_path / "tmpfs"
    mount.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {mounted.stderr.decode().strip()}")
    try:
        env = {**os.environ, "PYTHONPATH": f"{ROOT}:{ROOT / 'tests'}", "OMP_NUM_THREADS": "1"}
        proc = subprocess.run([sys.executable, "-c", FILL_A_TMPFS, str(mount)], capture_output=True, text=True,
                              env=env, cwd=ROOT, timeout=300)
        assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
        lines = proc.stdout.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("refused: writing the checkpoint in"), proc.stdout
        assert "No space left on device" in lines[0] and "frame 300) is intact" in lines[0]
        assert not (mount / "checkpoint.tmp").exists() and find_checkpoint(mount) == mount / "checkpoint"
        assert json.loads((mount / "checkpoint" / "manifest.json").read_text())["frames"] == 300
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


# ----------------------------------------------------------------------------- damaged dataset values
def _damage(data, kind):
    if kind == "nan observation":
        data["observation"][17, 3] = float("nan")
    elif kind == "inf next observation":
        data["next", "observation"][5, 0] = float("inf")
    elif kind == "nan reward":
        data["next", "reward"][42] = float("nan")
    elif kind == "rewards x 1e30":
        data["next", "reward"][:] *= 1e30
    elif kind == "actions x 1e6":
        data["action"][:] *= 1e6
    elif kind == "action outside the box":
        data["action"][250, 1] = 1.5
    return data


DAMAGE = [
    ("nan observation", "observation", 17, "is not finite (nan)"),
    ("inf next observation", "next/observation", 5, "is not finite (inf)"),
    ("nan reward", "next/reward", 42, "is not finite (nan)"),
    ("rewards x 1e30", "next/reward", 0, "is beyond |r| <= 1e+09"),
    ("actions x 1e6", "action", 0, "is outside the action box"),
    ("action outside the box", "action", 250, "is outside the action box [[-1.0, -1.0], [1.0, 1.0]] (1.5)"),
]


@pytest.mark.parametrize("kind, key, index, problem", DAMAGE)
def test_damaged_values_are_refused_at_load_naming_the_file_key_and_index(tmp_path, kind, key, index, problem):
    from qtopt_torchrl.manifest import list_files

    path = tmp_path / "ds"
    manifest = save_dataset(_transitions(), path, env_id="ReacherBulletEnv-v0", action_low=[-1, -1],
                            action_high=[1, 1])
    damaged = _damage(load_dataset(path)[0].clone(), kind)
    shutil.rmtree(path / "transitions")
    damaged.memmap(path / "transitions")
    manifest["files"] = list_files(path, path / "transitions")  # (the damaged files' checksums: only values are off)
    (path / "manifest.json").write_text(json.dumps(manifest))
    before = _tree(path)
    with pytest.raises(ConfigError) as err:
        load_dataset(path, env_id="ReacherBulletEnv-v0")
    message = str(err.value)
    assert message.startswith(f"dataset {path}: transitions/{key}.memmap at index {index} {problem}"), message
    assert "\n" not in message and "save it again" in message and _tree(path) == before


@pytest.mark.parametrize("kind, key, index, problem", DAMAGE)
def test_damaged_values_are_refused_at_save_and_nothing_is_written(tmp_path, kind, key, index, problem):
    path = tmp_path / "ds"
    with pytest.raises(ConfigError) as err:
        save_dataset(_damage(_transitions(), kind), path, env_id="ReacherBulletEnv-v0", action_low=[-1, -1],
                     action_high=[1, 1])
    message = str(err.value)
    assert message.startswith(f"cannot save the dataset {path}: its {key} {problem}"), message
    assert f" at index {index}: the data is damaged (nothing was written)" in message
    assert "\n" not in message and not path.exists() and not (tmp_path / "ds.tmp").exists()


def test_a_manifest_that_is_not_utf8_is_one_line_and_run_py_leaves_nothing_behind(tmp_path):
    path = tmp_path / "ds"
    save_dataset(_transitions(), path, env_id="ReacherBulletEnv-v0")
    raw = (path / "manifest.json").read_bytes()
    (path / "manifest.json").write_bytes(raw[:20] + b"\xff" + raw[21:])
    with pytest.raises(ConfigError, match=r"manifest.json cannot be read \(UnicodeDecodeError: .*\): it is damaged"):
        load_dataset(path)
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "run.py"), f"hydra.run.dir={run_dir}", *TINY, "data=mixed",
           f"data.offline_path={path}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd="/", timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"})
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "UnicodeDecodeError" in lines[0], proc.stderr[-2000:]
    assert not run_dir.exists()  # no .hydra/, no run.log


# ----------------------------------------------------------------------------- divergence
def test_the_divergence_bound_holds_at_gamma_1_and_names_a_remedy_that_works(tmp_path):
    from qtopt_torchrl.trainer import Q_BOUND_FACTOR, TrainingDiverged

    trainer = _trainer(tmp_path, "total_frames=300", "gamma=1.0", "env.max_episode_steps=50")
    trainer.reward_max = 2.0
    assert trainer.q_bound() == pytest.approx(Q_BOUND_FACTOR * 2.0 * 50)  # 100 x max|r| x the episode cap
    trainer.guard.check(torch.tensor([[0.1], [9999.0], [5.0]]), first_update=0)
    with pytest.raises(TrainingDiverged) as err:
        trainer.guard.check(torch.tensor([[0.1], [6e9], [5.0]]), first_update=0)
    message = str(err.value)
    assert "the mean Q estimate became 6e+09, beyond the bound |Q| <= 1e+04" in message
    assert "x the episode cap 50 (gamma = 1)" in message
    assert "start a fresh run in a new hydra.run.dir with a lower optim.lr" in message
    assert "resume=true would diverge again (it may change only total_frames, " in message
    assert "(or resume=true)" not in message and "\n" not in message
    trainer.env.close()
    trainer.eval_env.close()


# ----------------------------------------------------------------------------- resume corner cases
def test_a_resumed_run_writes_no_extra_checkpoint(tmp_path, monkeypatch):
    import qtopt_torchrl.checkpoint as checkpoint_module

    class Killed(Exception):
        pass

    real, saved = checkpoint_module.save_checkpoint, []

    def kill_after_the_first(run_dir, state, buffers):
        real(run_dir, state, buffers)
        saved.append(state["counters"]["frames"])
        if len(saved) == 1:
            raise Killed  # (killed right after the checkpoint at frame 300: the interval's, not the final one)

    monkeypatch.setattr(checkpoint_module, "save_checkpoint", kill_after_the_first)
    with pytest.raises(Killed):
        _trainer(tmp_path, "total_frames=600").train()
    resumed = _trainer(tmp_path, "total_frames=600", "resume=true")
    resumed.train()
    assert saved == [300, 600, 600]  # (the interval's and the final one; before, one at 301 too: 300's again)


def _tiny_checkpoint(run_dir, frames):
    return save_checkpoint(run_dir, {"counters": {"frames": frames}, "config": {"seed": 1}}, {})


@pytest.mark.parametrize("complete", [True, False])
def test_a_kill_between_the_checkpoints_renames_keeps_the_newer_complete_one(tmp_path, monkeypatch, complete):
    from pathlib import Path

    from qtopt_torchrl.checkpoint import settle_checkpoint

    _tiny_checkpoint(tmp_path, 300)
    real, renames = Path.rename, []

    def killed_at_the_second(self, target):
        renames.append(target)
        if len(renames) == 2:  # checkpoint -> checkpoint.old done, checkpoint.tmp -> checkpoint not
            raise KeyboardInterrupt
        return real(self, target)

    monkeypatch.setattr(Path, "rename", killed_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        _tiny_checkpoint(tmp_path, 600)
    monkeypatch.setattr(Path, "rename", real)
    assert not (tmp_path / "checkpoint").exists() and (tmp_path / "checkpoint.old").is_dir()
    if not complete:  # (a kill before the manifest was whole: the older checkpoint stays the one)
        (tmp_path / "checkpoint.tmp" / "manifest.json").write_text('{"format": "qtopt-tor')
    frames = 600 if complete else 300
    assert json.loads((find_checkpoint(tmp_path) / "manifest.json").read_text())["frames"] == frames
    settled = settle_checkpoint(tmp_path)
    assert json.loads((settled / "manifest.json").read_text())["frames"] == frames
    if complete:
        assert settled == tmp_path / "checkpoint" and not (tmp_path / "checkpoint.old").exists()


def test_a_budget_lowered_below_the_checkpoint_is_refused(trained, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(trained, run_dir)
    before = _tree(run_dir)
    # (as if killed after its checkpoint: eval.final_episodes may change on resume, and no final_eval.json exists)
    cfg = _compose("total_frames=150", "resume=true", "eval.final_episodes=2")
    with pytest.raises(ConfigError, match=r"total_frames=150, below the checkpoint's 300 frames .* pass total_frames "
                                          r">= 300 \(nothing was changed\)$"):
        check_run(cfg, run_dir)
    assert check_run(_compose("total_frames=600", "resume=true", "eval.final_episodes=2"), run_dir) == "resume"
    assert _tree(run_dir) == before


def test_a_checkpoint_path_that_is_a_file_is_refused(trained, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(trained, run_dir)
    shutil.rmtree(run_dir / "checkpoint")
    (run_dir / "checkpoint").write_text("not a checkpoint")
    for resume in ("true", "false"):
        with pytest.raises(ConfigError, match=r"checkpoint is a file, not a checkpoint directory: move it away"):
            check_run(_compose("total_frames=600", f"resume={resume}", "eval.final_episodes=0"), run_dir)
