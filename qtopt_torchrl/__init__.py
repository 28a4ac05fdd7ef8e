"""qtopt-torchrl: QT-Opt-family agents with Rainbow-style extensions, built on TorchRL."""
from __future__ import annotations

import logging

from qtopt_torchrl.version import __version__

# TorchRL logs every storage initialisation at INFO; keep the progress bar readable.
logging.getLogger("torchrl").setLevel(logging.WARNING)


def train(cfg, run_dir=None):
    """Train the agent described by a composed config (see ``qtopt_torchrl.cli.train``)."""
    from qtopt_torchrl.cli import train as _train

    return _train(cfg, run_dir)


__all__ = ["train", "__version__"]
