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
