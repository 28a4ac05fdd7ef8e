"""Distributed QT-Opt on Ray (``distributed=ray``): the same components as Ray actors.

Ray is an optional extra (``pip install -e ".[distributed]"``); nothing here imports it until a
distributed run starts. See ``docs/distributed.md``.
"""
from __future__ import annotations

import importlib.util

from qtopt_torchrl.errors import ConfigError

INSTALL_HINT = 'distributed=ray needs Ray, an optional extra: pip install -e ".[distributed]"'


def require_ray() -> None:
    """Stop with one line saying how to install Ray when it is missing."""
    if importlib.util.find_spec("ray") is None:
        raise ConfigError(INSTALL_HINT)


def distributed_trainer():
    """The ``DistributedTrainer`` class (imports Ray)."""
    require_ray()
    from qtopt_torchrl.distributed.trainer import DistributedTrainer

    return DistributedTrainer


__all__ = ["INSTALL_HINT", "distributed_trainer", "require_ray"]
