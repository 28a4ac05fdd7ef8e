"""Checkpoints: weights, targets, optimizer, data buffer, RNG states and counters, written atomically.

A checkpoint is the directory ``RUN_DIR/checkpoint`` holding ``state.pt``, one folder per data
buffer (TorchRL's ``ReplayBuffer.dumps`` format, filled rows only) and ``manifest.json`` (format,
version, frames and updates, and each file's byte size and SHA-256, as datasets have). It is written
to ``checkpoint.tmp`` first and swapped in by renames, so a crash mid-write leaves the previous
checkpoint intact; resume and ``evaluate`` verify every file against the manifest before reading it.
A write that fails (a full disk, whatever raises) removes ``checkpoint.tmp`` and stops the run with one line;
a kill between the swap's two renames leaves the complete new ``checkpoint.tmp`` beside ``checkpoint.old``,
and resume takes the new one (``find_checkpoint``, ``settle_checkpoint``).

``Checkpointer`` is what a trainer holds: it writes a run's parts, buffers, counters (``RunState``), schedule, RNG
states and env states as one checkpoint, and on resume puts every one of them back.
"""
from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from omegaconf import OmegaConf

from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.manifest import MANIFEST, list_files, valid_file_list, verify_files
from qtopt_torchrl.version import __version__

FORMAT = "qtopt-torchrl-checkpoint"
FORMAT_VERSION = 2  # 2: manifest.json with each file's size and SHA-256; buffers hold their filled rows only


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


def _checkpoint_bytes(state: dict[str, Any], buffers: dict[str, Any]) -> int:
    """What a checkpoint of ``state`` and ``buffers`` will take on disk, from above."""
    tensors = 0

    def visit(node):
        nonlocal tensors
        if torch.is_tensor(node):
            tensors += node.numel() * node.element_size()
        elif isinstance(node, dict):
            for value in node.values():
                visit(value)
        elif isinstance(node, (list, tuple)):
            for value in node:
                visit(value)

    visit(state)
    for buffer in buffers.values():
        try:
            storage = buffer.storage
            data, filled = storage._storage, len(storage)  # (TorchRL has no public handle on the rows)
            rows = data[:filled] if data is not None else None
            tensors += rows.bytes() if rows is not None else 0
            tensors += 16 * storage.max_size  # a prioritized sampler's two sum trees (float64)
        except Exception:  # noqa: BLE001  (a Ray buffer actor: its rows live in another process)
            tensors += 0
    return tensors + (1 << 20)  # metadata, pickled RNG states, the manifest


def save_checkpoint(run_dir: Path, state: dict[str, Any], buffers: dict[str, Any]) -> Path:
    """Write ``state`` (``torch.save``-able), ``buffers`` (name -> ReplayBuffer) and a manifest of
    every file's size and SHA-256 atomically; a disk without room stops with one line first."""
    final, tmp, old = run_dir / "checkpoint", run_dir / "checkpoint.tmp", run_dir / "checkpoint.old"
    shutil.rmtree(tmp, ignore_errors=True)
    # Memmaps written onto a full disk end in SIGBUS, which nothing can catch: check the room first
    # (the previous checkpoint stays until the new one is complete, so the new one needs all of it).
    needed, free = _checkpoint_bytes(state, buffers), shutil.disk_usage(run_dir).free
    if free < needed * 1.1:
        raise ConfigError(
            f"no room for a checkpoint in {run_dir}: it needs about {needed / 2**20:.0f} MiB and "
            f"{free / 2**20:.0f} MiB are free; free some space, then resume=true ({describe_disk(run_dir)})"
        )
    try:
        tmp.mkdir(parents=True)
        with allocated_memmaps():  # (a disk that fills up now raises ENOSPC, not SIGBUS)
            for name, buffer in buffers.items():
                buffer.dumps(tmp / name)
        torch.save({"format_version": FORMAT_VERSION, **state}, tmp / "state.pt")
        files = list_files(tmp)
        counters = state.get("counters", {})
        manifest = {
            "format": FORMAT, "format_version": FORMAT_VERSION,
            "frames": counters.get("frames"), "updates": counters.get("updates"),
            "buffers": sorted(buffers), "config": state.get("config"), "files": files,
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    except Exception as err:  # noqa: BLE001  (ENOSPC as OSError, or as torch's and tensordict's RuntimeErrors)
        shutil.rmtree(tmp, ignore_errors=True)  # leave no half checkpoint behind
        reason = err.strerror if isinstance(err, OSError) and err.strerror else f"{type(err).__name__}: {err}"
        raise ConfigError(
            f"writing the checkpoint in {run_dir} failed ({' '.join(str(reason).split())}); {describe_disk(run_dir)}: "
            f"fix it (free some space if the disk is full), then resume=true"
        ) from None
    except BaseException:  # (an interrupt mid-write: the same, and it goes on)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return final


@contextlib.contextmanager
def allocated_memmaps():
    """While inside: every file ``torch.from_file`` maps for writing (TorchRL's and tensordict's memmaps, which a
    buffer's ``dumps`` writes) has its blocks allocated first (``os.posix_fallocate``), so that a disk that fills
    up raises ``OSError`` (ENOSPC) there. Mapped over a sparse file, the first write to a page no block backs
    kills the process with SIGBUS, which nothing can catch; the space check before the write cannot exclude that
    (another process may fill the disk after it)."""
    real = torch.from_file

    def from_file(filename, shared=None, size=0, *args, dtype=None, **kwargs):
        if shared and size:
            fd = os.open(filename, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                os.posix_fallocate(fd, 0, size * (dtype or torch.get_default_dtype()).itemsize)
            finally:
                os.close(fd)
        return real(filename, shared, size, *args, dtype=dtype, **kwargs)

    torch.from_file = from_file
    try:
        yield
    finally:
        torch.from_file = real


def describe_disk(run_dir: Path) -> str:
    """What the run has on disk, in words, for messages that must tell the truth about it."""
    path = find_checkpoint(run_dir)
    if path is None:
        return "no checkpoint was written yet"
    frames = read_manifest(path, quiet=True).get("frames")
    return f"the last checkpoint ({path}{f', frame {frames}' if frames is not None else ''}) is intact"


def find_checkpoint(run_dir: Path) -> Path | None:
    """The run's last complete checkpoint: ``checkpoint``; else, after a kill before the last rename of
    ``save_checkpoint``, ``checkpoint.tmp`` where it is complete (its manifest written last, every file it lists
    there at its size), the newer one; else ``checkpoint.old``."""
    run_dir = Path(run_dir)
    final, tmp = run_dir / "checkpoint", run_dir / "checkpoint.tmp"
    if (final / MANIFEST).is_file() or (final / "state.pt").is_file():
        return final
    if _complete(tmp):  # (killed before the swap's second rename: newer than checkpoint.old, where there is one)
        return tmp
    old = run_dir / "checkpoint.old"
    if (old / MANIFEST).is_file() or (old / "state.pt").is_file():
        return old
    return None


def _complete(path: Path) -> bool:
    """Whether the checkpoint written to ``path`` got as far as its manifest, with every file it lists at its size."""
    manifest = read_manifest(path, quiet=True)
    if not valid_file_list(manifest.get("files")) or manifest.get("format_version") != FORMAT_VERSION:
        return False
    try:
        verify_files(path, manifest["files"], "checkpoint", checksums=False)
    except ConfigError:
        return False
    return True


def settle_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint to resume from (``find_checkpoint``), a swap a kill interrupted completed first: a complete
    ``checkpoint.tmp`` becomes ``checkpoint`` (the next save would otherwise remove it), ``checkpoint.old`` goes."""
    path = find_checkpoint(run_dir)
    if path is not None and path.name == "checkpoint.tmp":
        final = path.with_name("checkpoint")
        path.rename(final)
        shutil.rmtree(path.with_name("checkpoint.old"), ignore_errors=True)
        return final
    return path


def read_manifest(path: Path, quiet: bool = False) -> dict[str, Any]:
    """The manifest of the checkpoint ``path``; a one-line ``ConfigError`` unless it is one this
    library reads (``quiet``: an empty dict instead)."""
    try:
        manifest = json.loads((path / MANIFEST).read_text())
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise ValueError(f"its {MANIFEST} is not a qtopt-torchrl checkpoint manifest")
    except FileNotFoundError:
        if quiet:
            return {}
        raise ConfigError(
            f"checkpoint {path} has no {MANIFEST}: it was written before format version {FORMAT_VERSION} or is "
            f"incomplete; resume or evaluate it with the version that wrote it"
        ) from None
    except (OSError, ValueError) as err:
        if quiet:
            return {}
        raise ConfigError(f"checkpoint {path}: {MANIFEST} cannot be read ({err})") from None
    if manifest.get("format_version") != FORMAT_VERSION and not quiet:
        raise ConfigError(
            f"checkpoint {path} has format version {manifest.get('format_version')}, this library reads "
            f"{FORMAT_VERSION}: resume or evaluate it with the version that wrote it"
        )
    files = manifest.get("files")
    if not quiet and (not valid_file_list(files) or "state.pt" not in files):
        raise ConfigError(f"checkpoint {path}: {MANIFEST} lists no valid files (it must list state.pt): it is damaged")
    return manifest


def verify_checkpoint(path: Path, buffers: tuple[str, ...] = ()) -> dict[str, Any]:
    """Check every file of the checkpoint ``path`` against its manifest (size and SHA-256) and that it
    holds the buffer folders ``buffers``; returns the manifest. A mismatch is one line naming the file."""
    manifest = read_manifest(path)
    verify_files(path, manifest["files"], "checkpoint")
    for name in buffers:
        if not any(f.startswith(name + "/") for f in manifest["files"]):
            raise ConfigError(f"checkpoint {path} has no {name!r} buffer folder: it is incomplete")
    return manifest


def read_state(path: Path) -> dict[str, Any]:
    """``state.pt`` of the verified checkpoint ``path``."""
    try:
        return torch.load(path / "state.pt", map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises several types for a foreign file
        raise ConfigError(f"checkpoint {path / 'state.pt'} cannot be read ({type(err).__name__}: {err})") from None


def load_checkpoint(path: Path, buffers: dict[str, Any]) -> dict[str, Any]:
    """Verify the checkpoint ``path`` against its manifest, read ``state.pt`` and fill ``buffers``
    from their folders; one-line errors if anything is off."""
    verify_checkpoint(path, tuple(buffers))
    state = read_state(path)
    for name, buffer in buffers.items():
        buffer.loads(path / name)
    return state


@dataclass
class RunState:
    """A run's counters: what its checkpoints save of its progress (``counters``, ``train_returns``) besides the
    parts, buffers, schedule and RNG states."""

    frames: int = 0
    updates: int = 0
    train_episodes: int = 0  # training rollouts ended so far (episodes, unless data.rollout_frames)
    wall_time: float = 0.0  # seconds trained before this process took the run on (a resumed run's)
    reward_max: float = 0.0  # largest |reward| in the data so far (the divergence bound's scale)
    eval_frames: int = -1  # the frame of the last curve evaluation (-1: none yet)
    train_returns: list[float] = field(default_factory=list)


class Checkpointer:
    """The checkpoints of the run in ``run_dir``: ``save`` writes one, ``resume`` puts the last one back.

    Args:
        run_dir: the run's directory (``RUN_DIR/checkpoint``).
        cfg: the run's config (saved with each checkpoint; its ``env.id`` must be the checkpoint's on resume).
        parts: name -> anything with ``state_dict`` and ``load_state_dict`` (the loss, the optimizer, the target
            updater), each saved under its name.
        data: the run's data buffers (``MixedReplay``): the online one as ``data_buffer``, the offline one as
            ``offline_buffer`` (the training buffer is refilled by the next Bellman update: it is not saved).
    """

    def __init__(self, run_dir: Path, cfg, parts: dict[str, Any], data):
        self.run_dir, self.cfg, self.parts, self.data = Path(run_dir), cfg, parts, data

    def buffers(self) -> dict[str, Any]:
        names = {"data_buffer": self.data.online, "offline_buffer": self.data.offline}
        return {name: buffer for name, buffer in names.items() if buffer is not None}

    def save(self, state: RunState, wall_time_s: float, schedule, envs: dict) -> Path:
        """Write the checkpoint of now: ``wall_time_s`` trained so far, the ``schedule``'s counters (``next_eval``,
        ``next_checkpoint``) and ``envs``, the envs' states (``envs.env_states``)."""
        saved = {name: part.state_dict() for name, part in self.parts.items()}
        saved.update({
            "counters": {
                "reward_max": state.reward_max,
                "frames": state.frames,
                "updates": state.updates,
                "train_episodes": state.train_episodes,
                "wall_time_s": wall_time_s,
                **schedule.state_dict(),  # next_eval, next_checkpoint
                "eval_frames": state.eval_frames,
            },
            "train_returns": state.train_returns[-100:],
            "rng": rng_state(),
            "envs": envs,
            "env_id": self.cfg.env.id,
            "library_version": __version__,
            "config": OmegaConf.to_container(self.cfg, resolve=True),
        })
        return save_checkpoint(self.run_dir, saved, self.buffers())

    def resume(self, state: RunState, schedule, restore_envs: Callable[[dict | None], None]) -> Path:
        """Load the last checkpoint into the parts, the buffers, ``state`` and ``schedule``; hand its env states
        (``None`` in a checkpoint without them) to ``restore_envs``; set the global RNGs last. Returns its path."""
        path = settle_checkpoint(self.run_dir)  # (a complete checkpoint.tmp a kill left unrenamed is the newest)
        saved = load_checkpoint(path, self.buffers())  # (verified against its manifest)
        if saved["env_id"] != self.cfg.env.id:
            raise ConfigError(
                f"checkpoint {path} was trained on {saved['env_id']!r}, not env.id={self.cfg.env.id!r}"
            )
        for name, part in self.parts.items():
            part.load_state_dict(saved[name])
        c = saved["counters"]
        state.frames, state.updates, state.wall_time = c["frames"], c["updates"], c["wall_time_s"]
        state.train_episodes = c.get("train_episodes", 0)
        schedule.load_state_dict(c)
        state.eval_frames = c["eval_frames"]
        state.train_returns = list(saved["train_returns"])
        restore_envs(saved.get("envs"))
        state.reward_max = c.get("reward_max", 0.0)
        set_rng_state(saved["rng"])
        return path
