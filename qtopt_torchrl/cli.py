"""Shared command-line plumbing: bad input becomes one line on stderr and exit code 2."""
from __future__ import annotations

import contextlib
import os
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


def silence_c_stdout() -> None:
    """Send what C extensions print to stdout (pybullet's banner, ``argv[0]=`` per client) to
    /dev/null for the rest of the process; Python's ``sys.stdout`` keeps the real stdout.

    pybullet prints through a C buffer that is flushed at exit, so it would otherwise land after a
    command's real output (a JSON document, say) or inside the progress bar.
    """
    try:
        saved = os.dup(1)
        devnull = os.open(os.devnull, os.O_WRONLY)
    except OSError:
        return
    sys.stdout.flush()
    os.dup2(devnull, 1)
    os.close(devnull)
    sys.stdout = os.fdopen(saved, "w", buffering=1)
