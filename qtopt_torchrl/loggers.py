"""Where a run's scalars go (``logging.backend``): TorchRL's loggers, each in the run's directory.

- ``tensorboard``: ``RUN_DIR/tensorboard`` (the default);
- ``csv``: ``RUN_DIR/csv/scalars/<group>/<name>.csv`` (``eval/return_mean.csv``), a file a scalar;
- ``mlflow``: an MLflow store in ``RUN_DIR/mlflow.db`` (SQLite: MLflow 3 refuses new file stores), artifacts in
  ``RUN_DIR/mlartifacts`` (``pip install -e ".[mlflow]"``; ``mlflow ui --backend-store-uri sqlite:///RUN_DIR/mlflow.db``);
- ``wandb``: Weights & Biases, project ``logging.project``, files in ``RUN_DIR/wandb`` (``pip install -e ".[wandb]"``;
  ``WANDB_MODE=offline`` keeps the run on disk for ``wandb sync``);
- ``none``: nothing beyond ``eval.csv`` and ``run.log``.

``logging.tensorboard=false`` (from before the backends) is ``none`` whatever the backend says.
"""
from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf

from qtopt_torchrl.errors import ConfigError

EXTRAS = {"wandb": "wandb", "mlflow": "mlflow"}  # backend -> the module it needs (its pip extra has the name)


def logging_backend(cfg) -> str:
    """The backend ``cfg`` logs to (``none`` where ``logging.tensorboard`` is false)."""
    if not OmegaConf.select(cfg, "logging.tensorboard", default=True):
        return "none"
    return OmegaConf.select(cfg, "logging.backend", default="tensorboard")


def check_backend(cfg) -> None:
    """One line before anything is written when the backend's package is missing."""
    import importlib.util

    backend = logging_backend(cfg)
    module = EXTRAS.get(backend)
    if module is not None and importlib.util.find_spec(module) is None:
        raise ConfigError(f"logging.backend={backend} needs the {module} package: pip install -e \".[{backend}]\" "
                          f"-c constraints.txt (or pip install {module}), or pick logging.backend=tensorboard")


def make_logger(cfg, run_dir: Path, name: str):
    """TorchRL's logger of ``cfg``'s backend for the run ``name`` in ``run_dir`` (``None`` for ``none``)."""
    backend = logging_backend(cfg)
    if backend == "none":
        return None
    from torchrl.record.loggers import CSVLogger, TensorboardLogger, get_logger  # (TorchRL's, as is)

    run_dir = Path(run_dir)
    if backend == "tensorboard":
        return TensorboardLogger(exp_name="tensorboard", log_dir=str(run_dir))
    if backend == "csv":
        return CSVLogger(exp_name="csv", log_dir=str(run_dir))
    if backend == "mlflow":
        from torchrl.record.loggers.mlflow import MLFlowLogger

        return MLFlowLogger(name, tracking_uri=f"sqlite:///{run_dir.absolute() / 'mlflow.db'}",
                            artifact_location=(run_dir.absolute() / "mlartifacts").as_uri())
    project = OmegaConf.select(cfg, "logging.project", default="qtopt-torchrl")
    return get_logger("wandb", logger_name=str(run_dir), experiment_name=name,
                      wandb_kwargs={"project": project, "config": OmegaConf.to_container(cfg, resolve=True)})


def run_logger(cfg, run_dir: Path):
    """``make_logger`` for the run ``cfg`` in ``run_dir``, named as its outputs directory is (``config.run_name``)
    and its seed."""
    from qtopt_torchrl.config import run_name

    name = run_name(cfg.env.name, cfg.agent.name, cfg.get("variant_name"), cfg.replay.name,
                    cfg.replay.get("prioritize"), cfg.exploration.name, cfg.loss.name, cfg.data.mode,
                    OmegaConf.select(cfg, "distributed.name", default="none"))
    return make_logger(cfg, run_dir, f"{name}-seed{cfg.seed}")


def log_scalars(logger, scalars: dict[str, float], step: int) -> None:
    """Log each of ``scalars`` at ``step`` (nothing where there is no logger: ``none``, or before the run starts)."""
    if logger is None:
        return
    for name, value in scalars.items():
        logger.log_scalar(name, value, step=step)


def flush(logger) -> None:
    """Write out what the logger buffers (TensorBoard's writer; MLflow and W&B end their run)."""
    if logger is None:
        return
    experiment = getattr(logger, "experiment", None)
    if hasattr(experiment, "flush"):
        experiment.flush()
    try:
        import mlflow

        if type(logger).__name__ == "MLFlowLogger" and mlflow.active_run() is not None:
            mlflow.end_run()
    except ImportError:
        pass
    if type(logger).__name__ == "WandbLogger" and hasattr(experiment, "finish"):
        experiment.finish()
