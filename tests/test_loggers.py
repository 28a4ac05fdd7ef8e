"""logging.backend: the run's scalars through TorchRL's loggers, checked where they land (offline: a CSV file per
scalar, an MLflow SQLite store, W&B's offline run)."""
import os
import subprocess
import sys

import pytest

from test_end_to_end import ROOT, TINY


def _run(run_dir, *overrides, env=None):
    cmd = [sys.executable, str(ROOT / "run.py"), f"hydra.run.dir={run_dir}", *TINY, "total_frames=600", *overrides]
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run(cmd, capture_output=True, text=True, cwd="/", env=env, timeout=600)


def _evaluated_frames(run_dir):
    return [int(line.split(",")[0]) for line in (run_dir / "eval.csv").read_text().splitlines()[1:]]


def test_csv_backend_writes_each_scalar_at_each_evaluation(tmp_path):
    done = _run(tmp_path / "run", "logging.backend=csv")
    assert done.returncode == 0, done.stderr[-2000:]
    scalars = tmp_path / "run" / "csv" / "scalars"
    rows = (scalars / "eval" / "return_mean.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == _evaluated_frames(tmp_path / "run")
    assert (scalars / "train" / "loss.csv").exists() and not (tmp_path / "run" / "tensorboard").exists()


def test_mlflow_backend_logs_the_curve_into_a_file_store(tmp_path):
    pytest.importorskip("mlflow")
    done = _run(tmp_path / "run", "logging.backend=mlflow")
    assert done.returncode == 0, done.stderr[-2000:]
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'run' / 'mlflow.db'}")
    [experiment] = [e for e in client.search_experiments() if e.name.startswith("reacher-qtopt")]
    [run] = client.search_runs([experiment.experiment_id])
    history = client.get_metric_history(run.info.run_id, "eval/return_mean")
    assert sorted(m.step for m in history) == _evaluated_frames(tmp_path / "run")
    assert run.info.status == "FINISHED"


def test_wandb_backend_offline_keeps_the_run_on_disk(tmp_path):
    pytest.importorskip("wandb")
    done = _run(tmp_path / "run", "logging.backend=wandb", env={"WANDB_MODE": "offline", "WANDB_SILENT": "true"})
    assert done.returncode == 0, done.stderr[-2000:]
    [offline] = list((tmp_path / "run" / "wandb").glob("offline-run-*"))
    assert list(offline.glob("*.wandb"))  # (the run's record, for wandb sync)


def test_a_backend_whose_package_is_missing_is_one_line(tmp_path, monkeypatch):
    from omegaconf import OmegaConf

    from qtopt_torchrl.errors import ConfigError
    from qtopt_torchrl import loggers

    monkeypatch.setattr(loggers, "EXTRAS", {"wandb": "no_such_wandb_module"})
    with pytest.raises(ConfigError, match=r'logging.backend=wandb needs the no_such_wandb_module package: pip install'):
        loggers.check_backend(OmegaConf.create({"logging": {"backend": "wandb", "tensorboard": True}}))
