"""The file list of a ``manifest.json``, as checkpoints and datasets both write and verify it: each file's
byte size and SHA-256, so that a truncated, altered or missing file is caught before anything reads it."""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from qtopt_torchrl.errors import ConfigError

MANIFEST = "manifest.json"


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def list_files(root: Path, under: Path | None = None) -> dict[str, dict[str, Any]]:
    """``{path relative to root: {"bytes", "sha256"}}`` of every file below ``under`` (default: ``root``)."""
    return {
        str(f.relative_to(root)): {"bytes": f.stat().st_size, "sha256": sha256(f)}
        for f in sorted((under or root).rglob("*")) if f.is_file()
    }


def valid_file_list(files) -> bool:
    """Whether ``files`` is a file list as ``list_files`` writes it."""
    return isinstance(files, dict) and all(
        isinstance(m, dict) and isinstance(m.get("bytes"), int) and isinstance(m.get("sha256"), str)
        for m in files.values()
    )


def verify_files(path: Path, files: dict[str, dict[str, Any]], what: str, fix: str = "", checksums: bool = True) -> None:
    """Every file ``files`` lists exists below ``path`` with its size (and SHA-256 when ``checksums``); else one
    ``ConfigError`` line naming the file.

    Args:
        path: the directory the manifest describes.
        files: its file list (``list_files``).
        what: what ``path`` is, in the message (``checkpoint``, ``dataset``).
        fix: said after "it is incomplete" (``"; save it again"``).
        checksums: also compare every file's SHA-256 (sizes are always compared).
    """
    for name, meta in files.items():
        file = path / name
        if not file.is_file():
            raise ConfigError(f"{what} {path} is missing {name}: it is incomplete{fix}")
        size = file.stat().st_size
        if size != meta["bytes"]:
            raise ConfigError(
                f"{what} {path}: {name} has {size} bytes, the manifest says {meta['bytes']}: it is truncated or altered"
            )
        if checksums and sha256(file) != meta["sha256"]:
            raise ConfigError(f"{what} {path}: {name} does not match its SHA-256 in {MANIFEST}: it is corrupted")
