"""benchmarks/baseline_sac.py on a tiny budget: the trainer's files, its update schedule, reproducibility."""
import csv
import dataclasses
import importlib.util
import json

import pytest

from qtopt_torchrl.evaluation import FinalEval
from qtopt_torchrl.trainer import EVAL_COLUMNS, final_eval_seed
from tests.conftest import ROOT


def _baseline():
    spec = importlib.util.spec_from_file_location("baseline_sac", ROOT / "benchmarks" / "baseline_sac.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


TINY = dict(episode_cap=20, eval_interval=64, eval_episodes=2, final_episodes=3, progress=False,
            learning_starts=48, batch_size=16, hidden_sizes=[16], train_freq=8, gradient_steps=2)


def _rows(path):
    with (path / "eval.csv").open() as f:
        return list(csv.DictReader(f))


def test_sac_baseline_writes_the_trainers_files(tmp_path):
    sac = _baseline()
    result = sac.run(5, 160, tmp_path / "a", threads=1, **TINY)
    rows = _rows(tmp_path / "a")
    assert tuple(rows[0]) == EVAL_COLUMNS
    assert [int(r["frames"]) for r in rows] == [0, 64, 128, 160]
    # 8-frame batches; training from the batch that completes the 48 warm-up frames: 2 steps per batch
    assert int(rows[-1]["updates"]) == 2 * (160 - 48 + 8) // 8
    saved = json.loads((tmp_path / "a" / "final_eval.json").read_text())
    assert set(saved) == {f.name for f in dataclasses.fields(FinalEval)}
    assert saved == result and saved["episodes"] == 3 and saved["seed"] == final_eval_seed(5)
    assert saved["frames"] == 160 and saved["mean_episode_length"] == 20
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["gamma"] == 0.98 and config["tau"] == 0.02 and config["batch_size"] == 16

    again = sac.run(5, 160, tmp_path / "b", threads=1, **TINY)
    assert again == result  # same seed, same numbers
    assert [r["return_mean"] for r in _rows(tmp_path / "b")] == [r["return_mean"] for r in rows]


def test_sac_baseline_refuses_unknown_settings(tmp_path):
    with pytest.raises(SystemExit, match="unknown SAC setting"):
        _baseline().run(5, 16, tmp_path, threads=1, progress=False, learning_rate=1e-3)


def test_sac_baseline_resumed_mid_episode_writes_the_uninterrupted_curve(tmp_path, monkeypatch):
    sac = _baseline()
    whole = sac.run(5, 160, tmp_path / "whole", threads=1, **TINY)
    real_save, saved_at = sac.save_checkpoint, []

    def killed_at_frame_64(out, state, buffers):
        # a checkpoint after every batch (8 frames); the kill comes as frame 64's is about to be written, so
        # the last one is frame 56's: mid-episode (cap 20), past the 48-frame warm-up, with frame 64's eval
        # row already on disk (the resumed run must drop it and write it again)
        if state["counters"]["frames"] == 64:
            raise KeyboardInterrupt
        saved_at.append(state["counters"]["frames"])
        return real_save(out, state, buffers)

    monkeypatch.setattr(sac, "save_checkpoint", killed_at_frame_64)
    with pytest.raises(KeyboardInterrupt):
        sac.run(5, 160, tmp_path / "cut", threads=1, checkpoint_minutes=0, **TINY)
    assert saved_at[-1] == 56 and [int(r["frames"]) for r in _rows(tmp_path / "cut")] == [0, 64]
    monkeypatch.setattr(sac, "save_checkpoint", real_save)
    resumed = sac.run(5, 160, tmp_path / "cut", threads=1, resume=True, checkpoint_minutes=0, **TINY)

    assert resumed == whole  # the final evaluation: the same weights at the end
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]  # noqa: E731
    assert strip(_rows(tmp_path / "cut")) == strip(_rows(tmp_path / "whole"))
    with pytest.raises(SystemExit, match="finished run"):
        sac.run(5, 160, tmp_path / "cut", threads=1, resume=True, **TINY)


def test_sac_baseline_resume_refuses_other_settings_and_restarts_without_a_checkpoint(tmp_path, monkeypatch):
    sac = _baseline()
    monkeypatch.setattr(sac, "save_checkpoint", lambda *a: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):  # killed before its first checkpoint
        sac.run(5, 64, tmp_path / "a", threads=1, checkpoint_minutes=0, **TINY)
    assert (tmp_path / "a" / "eval.csv").exists() and not (tmp_path / "a" / "checkpoint").exists()
    monkeypatch.undo()
    sac.run(5, 64, tmp_path / "a", threads=1, resume=True, **{**TINY, "final_episodes": 0})
    assert [int(r["frames"]) for r in _rows(tmp_path / "a")] == [0, 64]  # started again from frame 0
    with pytest.raises(SystemExit, match="other settings.*batch_size"):
        sac.run(5, 128, tmp_path / "a", threads=1, resume=True, **{**TINY, "final_episodes": 0, "batch_size": 8})


def test_sac_baseline_command_line_keeps_the_envs_own_episode_cap(monkeypatch, tmp_path):
    # it capped every env's episodes at Reacher's 150 steps: a HalfCheetah run would have been another task
    sac = _baseline()
    calls = []
    monkeypatch.setattr(sac, "run", lambda *args, **kwargs: calls.append(kwargs) or {})
    sac.main(["--env", "HalfCheetahBulletEnv-v0", "--out", str(tmp_path / "c"), "--eval-interval", "10240"])
    sac.main(["--out", str(tmp_path / "r")])  # Reacher: its own 150
    sac.main(["--env", "HopperBulletEnv-v0", "--episode-cap", "500", "--out", str(tmp_path / "h")])
    assert [(c["env_id"], c["episode_cap"], c["eval_interval"]) for c in calls] == [
        ("HalfCheetahBulletEnv-v0", 1000, 10240), ("ReacherBulletEnv-v0", 150, 2048), ("HopperBulletEnv-v0", 500, 2048)]
