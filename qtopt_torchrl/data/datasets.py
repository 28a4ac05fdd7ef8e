"""Offline datasets: a data buffer saved as a directory, in TorchRL's memory-mapped TensorDict format.

    DATASET/
      manifest.json        format, version, env id, observation/action shapes and dtypes, size,
                           frames collected, the config that made it, library versions, and the
                           byte size and SHA-256 of every file (a truncated or altered file is caught)
      transitions/         TensorDict.memmap of the flat transitions (observation, action, next/...)

A dataset is written to ``DATASET.tmp`` and renamed into place, never over an existing path, so a
failed or interrupted save leaves nothing half-written, and loading only reads.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from qtopt_torchrl.data.buffers import TRANSITION_KEYS, select_transitions
from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.manifest import MANIFEST, list_files, valid_file_list, verify_files

FORMAT = "qtopt-torchrl-dataset"
FORMAT_VERSION = 1


def _library_versions() -> dict[str, str]:
    import tensordict
    import torchrl

    from qtopt_torchrl.version import __version__

    return {"qtopt_torchrl": __version__, "torch": torch.__version__, "torchrl": torchrl.__version__,
            "tensordict": tensordict.__version__}


def _spec(tensor: torch.Tensor) -> dict[str, Any]:
    return {"shape": list(tensor.shape[1:]), "dtype": str(tensor.dtype).replace("torch.", "")}


def save_dataset(
    transitions: TensorDictBase,
    path: str | Path,
    *,
    env_id: str,
    frames_collected: int | None = None,
    config: dict | None = None,
    replace: bool = False,
) -> dict[str, Any]:
    """Write ``transitions`` as a dataset at ``path``; returns the manifest.

    Args:
        transitions: transitions with at least ``TRANSITION_KEYS`` (any batch shape; flattened).
        path: the dataset directory to create.
        env_id: the Gymnasium id the transitions come from.
        frames_collected: environment frames of the run that collected them.
        config: the resolved config of that run.
        replace: a dataset already at ``path`` is replaced (a resumed run saving over the dataset it wrote
            before); it stays whole until the new one is complete, and a kill leaves the old one (at
            ``path``, or moved aside to ``path.old`` in the instant of the swap) or the new one.
            Without it, an existing ``path`` is refused.
    """
    path = Path(path)
    if path.exists() and not replace:
        raise ConfigError(f"dataset path {path} already exists: choose another path or delete it first")
    flat = select_transitions(transitions).cpu()
    if flat.numel() == 0:
        raise ConfigError(f"no transitions to save at {path}: the buffer is empty")
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        flat.memmap(tmp / "transitions")
        files = list_files(tmp, tmp / "transitions")
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "env_id": env_id,
            "observation": _spec(flat["observation"]),
            "action": _spec(flat["action"]),
            "num_transitions": flat.numel(),
            "frames_collected": frames_collected,
            "config": config,
            "versions": _library_versions(),
            "files": files,
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        if path.exists():  # (replace): the old one moves aside only once the new one is whole
            old = path.with_name(path.name + ".old")
            shutil.rmtree(old, ignore_errors=True)
            path.rename(old)
            tmp.rename(path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of the dataset at ``path``; a one-line ``ConfigError`` if it is not a dataset."""
    path = Path(path)
    if not path.is_dir():
        raise ConfigError(
            f"dataset {path} does not exist (or is not a directory): make it with the README's recipe "
            f"(\"Offline data\"): python run.py env=<env> variant=vanilla data.save_dataset=true "
            f"data.dataset_path={path} (the paper's vanilla online run, which the figures' mixed runs read)"
        )
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path} is not a dataset: it has no {MANIFEST}") from None
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"dataset {path}: {MANIFEST} cannot be read ({err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ConfigError(f"{path} is not a qtopt-torchrl dataset (its {MANIFEST} has another format)")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ConfigError(
            f"dataset {path} has format version {manifest.get('format_version')}, this library reads "
            f"{FORMAT_VERSION}: convert it with the version that wrote it"
        )
    _check_manifest(path, manifest)
    return manifest


def _check_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Every key loading reads is there with its type, and the file list covers the transitions
    (an empty ``files`` would skip verification)."""
    def spec_ok(spec) -> bool:
        return isinstance(spec, dict) and isinstance(spec.get("shape"), list) and isinstance(spec.get("dtype"), str)

    checks = {
        "env_id": lambda v: isinstance(v, str),
        "observation": spec_ok,
        "action": spec_ok,
        "num_transitions": lambda v: isinstance(v, int) and not isinstance(v, bool) and v > 0,
        "files": valid_file_list,
    }
    for key, ok in checks.items():
        if key not in manifest:
            raise ConfigError(f"dataset {path}: {MANIFEST} has no {key!r}: it is damaged; save the dataset again")
        if not ok(manifest[key]):
            raise ConfigError(f"dataset {path}: {MANIFEST} has a malformed {key!r}: it is damaged; save the dataset again")
    if "transitions/meta.json" not in manifest["files"]:
        raise ConfigError(
            f"dataset {path}: {MANIFEST} lists no transitions/meta.json (files: {len(manifest['files'])}): "
            f"it is damaged or incomplete; save the dataset again"
        )


def load_dataset(
    path: str | Path,
    *,
    env_id: str | None = None,
    observation_dim: int | None = None,
    action_dim: int | None = None,
    checksums: bool = True,
) -> tuple[TensorDict, dict[str, Any]]:
    """Load the dataset at ``path`` (memory-mapped, read-only use) after checking it.

    Args:
        path: the dataset directory.
        env_id, observation_dim, action_dim: what the env being trained has; a mismatch with the
            manifest is an error naming both.
        checksums: verify every file's SHA-256 (sizes are always checked).

    Returns:
        ``(transitions, manifest)``.
    """
    path = Path(path)
    manifest = read_manifest(path)
    if env_id is not None and manifest["env_id"] != env_id:
        raise ConfigError(f"dataset {path} was collected on {manifest['env_id']!r}, not on {env_id!r}")
    for key, dim in (("observation", observation_dim), ("action", action_dim)):
        if dim is not None and manifest[key]["shape"] != [dim]:
            raise ConfigError(
                f"dataset {path} has {key} shape {manifest[key]['shape']}, the env has [{dim}]"
            )
    verify_files(path, manifest["files"], "dataset", "; save it again", checksums)
    try:
        transitions = TensorDict.load_memmap(path / "transitions")
    except Exception as err:  # tensordict raises several types for damaged metadata
        raise ConfigError(f"dataset {path}: transitions cannot be loaded ({type(err).__name__}: {err})") from None
    missing = [k for k in TRANSITION_KEYS if k not in transitions.keys(True)]
    if missing or transitions.numel() != manifest["num_transitions"]:
        raise ConfigError(f"dataset {path} does not match its manifest (missing keys {missing} or wrong size)")
    return transitions, manifest


def episode_statistics(transitions: TensorDictBase) -> dict[str, Any]:
    """Return per episode (segments ending in ``done``), reward range and terminal share."""
    reward = transitions["next", "reward"].reshape(-1).double()
    done = transitions["next", "done"].reshape(-1)
    terminated = transitions["next", "terminated"].reshape(-1)
    ends = done.nonzero().reshape(-1)
    starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1]) if len(ends) else ends
    cumulative = torch.cat([reward.new_zeros(1), reward.cumsum(0)])
    returns = cumulative[ends + 1] - cumulative[starts]
    stats = {
        "transitions": int(reward.numel()),
        "episodes": int(len(ends)),
        "reward_min": float(reward.min()),
        "reward_max": float(reward.max()),
        "reward_mean": float(reward.mean()),
        "terminal_share": float(terminated.float().mean()),
    }
    if len(returns):
        stats.update(
            return_mean=float(returns.mean()), return_std=float(returns.std()) if len(returns) > 1 else 0.0,
            return_min=float(returns.min()), return_max=float(returns.max()),
        )
    return stats
