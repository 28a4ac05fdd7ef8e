"""Multirun plumbing: a failed job is recorded and the sweep goes on; the failures are listed at the end.

Each job that raises writes ``FAILED.txt`` (the one-line error, then the traceback) into its own run
directory. ``SweepReport`` (a Hydra callback, registered in ``conf/config.yaml``) prints, when the
multirun ends, how many jobs ran and which failed, with their first line.
"""
from __future__ import annotations

import sys
import traceback
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode

FAILED = "FAILED.txt"


def in_multirun() -> bool:
    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def record_failure(error: BaseException) -> Path:
    """Write the job's error to ``FAILED.txt`` in its run directory and say so on stderr."""
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    first = f"{type(error).__name__}: {error}".splitlines()[0]
    (run_dir / FAILED).write_text(first + "\n\n" + "".join(traceback.format_exception(error)))
    print(f"job {HydraConfig.get().job.num} failed ({first}); the sweep goes on", file=sys.stderr)
    return run_dir


class SweepReport(Callback):
    """At the end of a multirun: the jobs run and the failed ones, from their ``FAILED.txt``."""

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        jobs = sorted(p.parent for p in sweep_dir.rglob(".hydra/config.yaml") if p.parent.parent != sweep_dir.parent)
        failed = sorted(sweep_dir.rglob(FAILED))
        print(f"sweep {sweep_dir}: {len(jobs)} jobs, {len(failed)} failed", file=sys.stderr)
        for path in failed:
            print(f"  FAILED {path.parent}: {path.read_text().splitlines()[0]}", file=sys.stderr)
