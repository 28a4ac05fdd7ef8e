"""``machine.json``: what a run's numbers depend on beyond its config, recorded in its run directory.

The same seed and config give the same numbers on the same machine, not on every machine: ``precision.cem=auto``
scores the CEM's candidates in bf16 on CPUs with AMX or AVX-512 BF16 (through the fused AMX kernel where it
builds) and in fp32 elsewhere, so one config run on two kinds of CPU picks different actions from the first
evaluation on (seen here: the same Hopper job's untrained policy returned 13.22 on an AMX machine, 12.39 on an
AVX2 one). The trainer records the machine at each start and resume (``record_machine``), a resume on a machine
of other numerics is warned about and recorded as a second segment, and ``analysis table`` says when the runs of
one table do not share their numerics (``RunCurve.numerics``).

A matching config proves matching code only with the code's version beside it, so each segment also records the
package's git commit and whether its checkout was clean (``code_version``; absent outside a git checkout), and a
resume on another commit adds a segment too, without the numerics warning: other code is not other numerics.
``analysis table`` flags runs without a commit and curves whose runs ran different commits (``run_code``).
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
from pathlib import Path

MACHINE = "machine.json"
NUMERICS_KEYS = ("cem_scoring", "fused_kernel", "cpu_capability", "torch")  # what changes a run's numbers
CODE_KEYS = ("commit", "tree_clean")  # which code made them (``code_version``)


def cpu_model() -> str:
    """The CPU's model name as ``/proc/cpuinfo`` gives it (the platform's processor string elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _git(repo: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):  # no git on this machine, or it hung
        return None
    return done.stdout if done.returncode == 0 else None


def code_version(package: Path | None = None) -> dict:
    """``{"commit": HEAD, "tree_clean": no uncommitted change}`` of the git checkout the package is imported from,
    ``{}`` where it is none (an installed wheel, an exported tree, no git). Untracked files count as changes: a
    module not yet added is code the commit does not hold."""
    package = Path(package or Path(__file__).resolve().parent)
    top = _git(package, "rev-parse", "--show-toplevel")
    # (a package installed into a venv inside some other checkout would otherwise report that checkout's commit)
    if top is None or Path(top.strip()).resolve() != package.parent.resolve():
        return {}
    commit, status = _git(package, "rev-parse", "HEAD"), _git(package, "status", "--porcelain")
    if commit is None or status is None:  # (a repository without a commit yet)
        return {}
    return {"commit": commit.strip(), "tree_clean": status.strip() == ""}


def describe(device, backend) -> dict:
    """This process's machine as far as a run's numbers go, under ``backend`` (the run's ``fast.Backend``, chosen for
    ``device``): the CEM's scoring dtype (``precision.cem`` resolved here), whether the fused AMX kernel scores it, the
    CPU's SIMD level (or the GPU), torch's version; then, for reading wall times, the CPU model, cores and torch
    threads; then the code's commit and whether its tree was clean, where it is a git checkout (``code_version``).
    (torch is imported here: ``analysis`` reads the records without it.)"""
    import torch

    if device.type == "cuda":
        capability = f"cuda {torch.cuda.get_device_name(device)}"
    else:
        capability = torch.backends.cpu.get_cpu_capability()
    return {
        "cem_scoring": "bf16" if backend.dtype is torch.bfloat16 else "fp32",
        "fused_kernel": backend.scoring == "fused",
        "cpu_capability": capability,
        "torch": torch.__version__,
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "python": platform.python_version(),
        **code_version(),
    }


def numerics(record: dict) -> dict:
    return {key: record.get(key) for key in NUMERICS_KEYS}


def code(record: dict) -> dict:
    return {key: record.get(key) for key in CODE_KEYS}


def read_segments(run_dir: Path) -> list[dict]:
    """The run's recorded segments (one per start or resume on other numerics), ``[]`` without ``machine.json``
    or where it cannot be read (a record, never a reason to refuse a run)."""
    try:
        segments = json.loads((Path(run_dir) / MACHINE).read_text()).get("segments", [])
    except (OSError, ValueError, AttributeError):
        return []
    return [s for s in segments if isinstance(s, dict)] if isinstance(segments, list) else []


def record_machine(run_dir: Path, record: dict, from_frame: int) -> str | None:
    """Write ``record`` into ``run_dir/machine.json``: a run started at frame 0 gets it as its one segment; a
    resumed one keeps its segments and adds this one where its numerics differ from the last (then returns the
    warning to log: the curve after ``from_frame`` was computed otherwise than before it) or its code does (the
    commit, or a clean tree against a changed one: no warning, the numbers' precision is the same)."""
    from qtopt_torchrl.config import write_atomically

    segments = read_segments(run_dir) if from_frame > 0 else []
    warning = None
    if segments and numerics(segments[-1]) != numerics(record):
        before, now = numerics(segments[-1]), numerics(record)
        changed = ", ".join(f"{k} {before[k]} -> {now[k]}" for k in NUMERICS_KEYS if before[k] != now[k])
        warning = (f"{run_dir} resumes at frame {from_frame:,} on a machine of other numerics ({changed}): its curve "
                   f"mixes both; {MACHINE} records each part")
    if not segments or warning or code(segments[-1]) != code(record):
        segments.append({"from_frame": int(from_frame), **record})
    write_atomically(Path(run_dir) / MACHINE, json.dumps({"segments": segments}, indent=2) + "\n")
    return warning


def run_numerics(run_dir: Path) -> str | None:
    """``bf16`` / ``fp32`` (the CEM's scoring, with ``+AMX`` for the fused kernel), ``A then B`` for a run resumed
    on other numerics, ``None`` for a run without ``machine.json`` (one from before it was recorded)."""
    parts = []
    for segment in read_segments(run_dir):
        text = str(segment.get("cem_scoring")) + ("+AMX" if segment.get("fused_kernel") else "")
        text += f" ({segment.get('cpu_capability')})"
        if not parts or parts[-1] != text:
            parts.append(text)
    return " then ".join(parts) if parts else None


def run_code(run_dir: Path) -> tuple[tuple[str, ...], bool | None]:
    """The commits a run ran (one per segment that changed it, in order; ``()``: none recorded, a run from before
    commits were recorded or outside a git checkout) and whether every segment's tree was clean (``None``: not
    recorded for some segment)."""
    segments = read_segments(run_dir)
    commits: list[str] = []
    for segment in segments:
        commit = segment.get("commit")
        if isinstance(commit, str) and (not commits or commits[-1] != commit):
            commits.append(commit)
    cleans = [segment.get("tree_clean") for segment in segments]
    clean = all(cleans) if cleans and all(isinstance(c, bool) for c in cleans) else None
    return tuple(commits), clean


def main() -> None:
    """``python -m qtopt_torchrl.machine``: this machine's record as a run here would write it (``precision.cem=auto``),
    to check before continuing a figure whose runs' ``machine.json`` say otherwise."""
    import torch

    from qtopt_torchrl.fast import Backend

    cpu = torch.device("cpu")
    print(json.dumps(describe(cpu, Backend.choose("auto", cpu)), indent=2))


if __name__ == "__main__":
    main()
