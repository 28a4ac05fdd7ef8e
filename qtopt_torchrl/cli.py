"""Shared command-line plumbing: bad input becomes one line on stderr and exit code 2."""
from __future__ import annotations

import contextlib
import sys

from qtopt_torchrl.errors import ConfigError


@contextlib.contextmanager
def main_guard():
    """Turn ``ConfigError`` and ``TrainingDiverged`` into ``error: <one line>`` and exit 2."""
    from qtopt_torchrl.trainer import TrainingDiverged

    try:
        yield
    except (ConfigError, TrainingDiverged) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
