"""Offline datasets: a data buffer saved as a directory, in TorchRL's memory-mapped TensorDict format.

    DATASET/
      manifest.json        format, version, env id, observation/action shapes and dtypes, the action box, size,
                           the n-step horizon and gamma of the transitions, frames collected, the config that
                           made it, library versions, and the byte size and SHA-256 of every file (a truncated
                           or altered file is caught)
      transitions/         TensorDict.memmap of the flat transitions (observation, action, next/..., and for
                           n-step returns their ``discount``)

A dataset is written to ``DATASET.tmp`` and renamed into place, never over an existing path, so a
failed or interrupted save leaves nothing half-written, and loading only reads.

n-step returns. A run with ``stabilizers.n_step`` = n > 1 stores ``R = sum_{k<m} gamma^k r_{t+k}`` and
``s_{t+m}`` (``data.nstep``); each such transition keeps its bootstrap's ``discount`` (``gamma^m``), and the
manifest says ``n_step`` and ``gamma``. The returns are summed with that gamma and cut at that horizon, so such a
dataset serves only runs with the same ``n_step`` and ``gamma``; a one-step dataset serves every one-step run,
whatever its gamma (``check_serves``, before training). Values are checked at save and at load
(``check_values``): finite observations, rewards and discounts, actions inside the action box.
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from qtopt_torchrl.data.buffers import TRANSITION_KEYS, select_transitions
from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.manifest import MANIFEST, list_files, valid_file_list, verify_files
from qtopt_torchrl.objectives.stabilizers import DISCOUNT_KEY

FORMAT = "qtopt-torchrl-dataset"
FORMAT_VERSION = 2  # 2: n_step, gamma and the action box in the manifest, each n-step transition's discount
READ_VERSIONS = (1, 2)  # (1: the transitions are one-step unless the config that made them says n_step > 1)
# The largest |reward| a dataset may hold: no Gymnasium or PyBullet task comes near it, so beyond it is damage or
# a unit error, on which a critic trains to Q values of 1e30 and more, where the divergence bound scales with it.
REWARD_LIMIT = 1e9
ACTION_TOLERANCE = 1e-5  # (of the box's width: a clipped float32 action may sit one rounding outside)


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
    n_step: int = 1,
    gamma: float | None = None,
    action_low=None,
    action_high=None,
) -> dict[str, Any]:
    """Write ``transitions`` as a dataset at ``path``; returns the manifest.

    Args:
        transitions: transitions with at least ``TRANSITION_KEYS`` (any batch shape; flattened), and ``discount``
            where ``n_step`` > 1.
        path: the dataset directory to create.
        env_id: the Gymnasium id the transitions come from.
        frames_collected: environment frames of the run that collected them.
        config: the resolved config of that run.
        n_step, gamma: the horizon and discount the transitions' returns were formed with (``stabilizers.n_step``,
            ``gamma`` of the run that collected them).
        action_low, action_high: the env's action box (``[A]`` each), kept in the manifest and checked at load;
            ``None``: not known (the actions are then only checked to be finite).
        replace: a dataset already at ``path`` is replaced (a resumed run saving over the dataset it wrote
            before); it stays whole until the new one is complete, and a kill leaves the old one (at
            ``path``, or moved aside to ``path.old`` in the instant of the swap) or the new one.
            Without it, an existing ``path`` is refused.
    """
    path = Path(path)
    if path.exists() and not replace:
        raise ConfigError(f"dataset path {path} already exists: choose another path or delete it first")
    if not (isinstance(n_step, int) and n_step >= 1):
        raise ConfigError(f"dataset {path}: n_step={n_step!r} must be an integer >= 1")
    flat = select_transitions(transitions).cpu()
    if n_step > 1:  # (the n-step returns bootstrap with their own discount: without it they are wrong for every run)
        if DISCOUNT_KEY not in transitions.keys():
            raise ConfigError(f"cannot save {n_step}-step transitions at {path} without their {DISCOUNT_KEY!r}")
        flat.set(DISCOUNT_KEY, transitions.get(DISCOUNT_KEY).reshape(flat.numel(), -1).cpu())
    if flat.numel() == 0:
        raise ConfigError(f"no transitions to save at {path}: the buffer is empty")
    box = None if action_low is None else {
        "low": torch.as_tensor(action_low, dtype=torch.float64).reshape(-1).tolist(),
        "high": torch.as_tensor(action_high, dtype=torch.float64).reshape(-1).tolist(),
    }
    check_values(flat, box, lambda key, i, problem: (
        f"cannot save the dataset {path}: its {_name(key)} {problem} at index {i}: the data is damaged (nothing was "
        f"written)"))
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
            "action_box": box,
            "num_transitions": flat.numel(),
            "n_step": n_step,
            "gamma": None if gamma is None else float(gamma),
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


def read_manifest(path: str | Path, env: str | None = None, frames: int | None = None) -> dict[str, Any]:
    """The manifest of the dataset at ``path``; a one-line ``ConfigError`` if it is not a dataset (for a missing
    one, the command that makes it, with the run's ``env`` name and its full budget ``frames`` where given)."""
    path = Path(path)
    if not path.is_dir():
        budget = f" total_frames={frames}" if frames else ""
        raise ConfigError(
            f"dataset {path} does not exist (or is not a directory): make it with the README's recipe "
            f"(\"Offline data\"): python run.py env={env or '<env>'} variant=vanilla{budget} data.save_dataset=true "
            f"data.dataset_path={path} (the paper's vanilla online run, which the figures' mixed runs read)"
        )
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path} is not a dataset: it has no {MANIFEST}") from None
    except (OSError, ValueError) as err:  # (ValueError: bad JSON, and a byte that is not UTF-8)
        raise ConfigError(f"dataset {path}: {MANIFEST} cannot be read ({type(err).__name__}: {err}): it is "
                          f"damaged; save the dataset again") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ConfigError(f"{path} is not a qtopt-torchrl dataset (its {MANIFEST} has another format)")
    if manifest.get("format_version") not in READ_VERSIONS:
        raise ConfigError(
            f"dataset {path} has format version {manifest.get('format_version')}, this library reads "
            f"{', '.join(map(str, READ_VERSIONS))}: convert it with the version that wrote it"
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
    if manifest.get("format_version", FORMAT_VERSION) >= 2:
        def box_ok(box) -> bool:
            return box is None or (isinstance(box, dict) and all(
                isinstance(box.get(end), list) and len(box[end]) == math.prod(manifest["action"]["shape"])
                and all(isinstance(x, (int, float)) and math.isfinite(x) for x in box[end]) for end in ("low", "high")))

        checks.update({
            "n_step": lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
            "gamma": lambda v: v is None or (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1),
            "action_box": box_ok,
        })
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


def horizon(manifest: dict[str, Any]) -> tuple[int, float | None]:
    """``(n_step, gamma)`` the dataset's returns were formed with: its manifest's, or for a version-1 dataset (which
    kept neither) those of the config that made it (one-step where it says nothing)."""
    if "n_step" in manifest:
        return manifest["n_step"], manifest.get("gamma")
    config = manifest.get("config") if isinstance(manifest.get("config"), dict) else {}
    stabilizers = config.get("stabilizers") if isinstance(config.get("stabilizers"), dict) else {}
    n_step = stabilizers.get("n_step", 1)
    return (n_step if isinstance(n_step, int) and n_step >= 1 else 1), config.get("gamma")


def check_serves(path: str | Path, manifest: dict[str, Any], n_step: int, gamma: float) -> None:
    """One-line ``ConfigError`` unless the dataset's transitions are the targets a run with ``n_step`` and ``gamma``
    trains on: the same horizon, and for n-step returns (summed with the dataset's gamma) the same gamma."""
    have, have_gamma = horizon(manifest)
    if have > 1 and "n_step" not in manifest:
        raise ConfigError(
            f"dataset {path} was saved by a stabilizers.n_step={have} run before datasets kept the discount of their "
            f"n-step returns: no run can bootstrap them; save it again from that run's checkpoint with this version "
            f"(python -m qtopt_torchrl.datasets from-checkpoint RUN_DIR OUT)")
    if have != n_step:
        raise ConfigError(
            f"dataset {path} holds {have}-step transitions, the run has stabilizers.n_step={n_step}: pass "
            f"stabilizers.n_step={have}, or a dataset saved by a stabilizers.n_step={n_step} run")
    if have > 1 and (have_gamma is None or not math.isclose(float(have_gamma), float(gamma), rel_tol=1e-9)):
        raise ConfigError(
            f"dataset {path} holds {have}-step returns summed with gamma={have_gamma}, the run has gamma={gamma}: "
            f"pass gamma={have_gamma}, or a dataset saved by a run with gamma={gamma}")


def _name(key) -> str:
    return "/".join(key) if isinstance(key, tuple) else key


def check_values(transitions: TensorDictBase, box: dict | None, message) -> None:
    """Raise ``ConfigError(message(key, index, problem))`` at the first bad value: a non-finite observation, reward
    or discount, a reward beyond ``REWARD_LIMIT``, a discount outside [0, 1], an action that is not finite or (with
    ``box``, ``{"low", "high"}``) outside the action box. One pass over each key."""
    def first(bad: torch.Tensor) -> int | None:
        rows = bad.reshape(bad.shape[0], -1).any(-1)
        return int(rows.nonzero()[0]) if bool(rows.any()) else None

    keys = transitions.keys(True, True)
    for key in ("observation", ("next", "observation"), ("next", "reward"), DISCOUNT_KEY, "action"):
        if key not in keys:
            continue
        value = transitions.get(key)
        problems = [(~torch.isfinite(value), "is not finite")]
        if key == ("next", "reward"):
            problems.append((value.abs() > REWARD_LIMIT, f"is beyond |r| <= {REWARD_LIMIT:g}"))
        elif key == DISCOUNT_KEY:
            problems.append(((value < 0) | (value > 1), "is outside [0, 1]"))
        elif key == "action" and box is not None:
            low = torch.as_tensor(box["low"], dtype=value.dtype)
            high = torch.as_tensor(box["high"], dtype=value.dtype)
            slack = ACTION_TOLERANCE * (high - low)
            problems.append(((value < low - slack) | (value > high + slack), f"is outside the action box [{box['low']}, "
                                                                               f"{box['high']}]"))
        for bad, problem in problems:
            index = first(bad)
            if index is not None:
                shown = value[index].reshape(-1)[bad[index].reshape(-1)][0].item()
                raise ConfigError(message(key, index, f"{problem} ({shown:g})"))


def load_dataset(
    path: str | Path,
    *,
    env_id: str | None = None,
    observation_dim: int | None = None,
    action_dim: int | None = None,
    checksums: bool = True,
    n_step: int | None = None,
    gamma: float | None = None,
    action_low=None,
    action_high=None,
) -> tuple[TensorDict, dict[str, Any]]:
    """Load the dataset at ``path`` (memory-mapped, read-only use) after checking it.

    Args:
        path: the dataset directory.
        env_id, observation_dim, action_dim: what the env being trained has; a mismatch with the
            manifest is an error naming both.
        checksums: verify every file's SHA-256 (sizes are always checked).
        n_step, gamma: the horizon and discount of the run that trains on it (``check_serves``); ``None``: any.
        action_low, action_high: the env's action box, where the manifest keeps none (a version-1 dataset).

    Returns:
        ``(transitions, manifest)``.
    """
    path = Path(path)
    manifest = read_manifest(path)
    if n_step is not None:
        check_serves(path, manifest, n_step, gamma)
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
    needed = (*TRANSITION_KEYS, DISCOUNT_KEY) if horizon(manifest)[0] > 1 and "n_step" in manifest else TRANSITION_KEYS
    missing = [k for k in needed if k not in transitions.keys(True)]
    if missing or transitions.numel() != manifest["num_transitions"]:
        raise ConfigError(f"dataset {path} does not match its manifest (missing keys {missing} or wrong size)")
    box = manifest.get("action_box")
    if box is None and action_low is not None:
        box = {"low": torch.as_tensor(action_low).reshape(-1).tolist(), "high": torch.as_tensor(action_high).reshape(-1).tolist()}
    check_values(transitions, box, lambda key, i, problem: (
        f"dataset {path}: transitions/{_name(key)}.memmap at index {i} {problem}: the dataset is damaged; save it "
        f"again from the run that collected it"))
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
