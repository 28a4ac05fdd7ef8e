"""Checkpoints: weights, targets, optimizer, data buffer, RNG states and counters, written atomically.

A checkpoint is the directory ``RUN_DIR/checkpoint`` holding ``state.pt`` and one folder per data
buffer (TorchRL's ``ReplayBuffer.dumps`` format). It is written to ``checkpoint.tmp`` first and
swapped in by renames, so a crash mid-write leaves the previous checkpoint intact.
"""
from __future__ import annotations

import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qtopt_torchrl.errors import ConfigError

FORMAT_VERSION = 1


def rng_state() -> dict[str, Any]:
    """The states of Python's, NumPy's and torch's global RNGs."""
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(run_dir: Path, state: dict[str, Any], buffers: dict[str, Any]) -> Path:
    """Write ``state`` (``torch.save``-able) and ``buffers`` (name -> ReplayBuffer) atomically."""
    final, tmp, old = run_dir / "checkpoint", run_dir / "checkpoint.tmp", run_dir / "checkpoint.old"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name, buffer in buffers.items():
        buffer.dumps(tmp / name)
    torch.save({"format_version": FORMAT_VERSION, **state}, tmp / "state.pt")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def find_checkpoint(run_dir: Path) -> Path | None:
    """The run's last complete checkpoint (``checkpoint``, else ``checkpoint.old`` after a crash)."""
    for name in ("checkpoint", "checkpoint.old"):
        path = run_dir / name
        if (path / "state.pt").is_file():
            return path
    return None


def load_checkpoint(path: Path, buffers: dict[str, Any]) -> dict[str, Any]:
    """Read ``state.pt`` and fill ``buffers`` from their folders; one-line errors if anything is off."""
    try:
        state = torch.load(path / "state.pt", map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises several types for a truncated or foreign file
        raise ConfigError(f"checkpoint {path / 'state.pt'} cannot be read ({type(err).__name__}: {err})") from None
    if state.get("format_version") != FORMAT_VERSION:
        raise ConfigError(
            f"checkpoint {path} has format version {state.get('format_version')}, this library reads "
            f"{FORMAT_VERSION}: resume it with the version that wrote it"
        )
    for name, buffer in buffers.items():
        if not (path / name).is_dir():
            raise ConfigError(f"checkpoint {path} has no {name!r} buffer folder: it is incomplete")
        buffer.loads(path / name)
    return state
