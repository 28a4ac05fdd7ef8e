"""Figures and tables of a sweep (or of any directory of runs).

    python -m qtopt_torchrl.analysis plot SWEEP_DIR [--out DIR]     one PNG per figure (experiment)
    python -m qtopt_torchrl.analysis table SWEEP_DIR [--threshold R] the jobs done / partial / missing, then a
                                                                    markdown table per figure

Runs are grouped by their resolved configs (``experiment_name``, then every varying value but the
seed); failed or unfinished jobs are listed, and what is there is still plotted.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from qtopt_torchrl.analysis.curves import default_threshold, group_runs, plot_figure, scan, table
from qtopt_torchrl.cli import main_guard
from qtopt_torchrl.sweeps import format_status, sweep_status


def _report(found) -> None:
    for path, error in found.failed:
        print(f"failed run (not plotted): {path}: {error}", file=sys.stderr)
    for path in found.missing:
        print(f"unfinished run (no eval.csv, not plotted): {path}", file=sys.stderr)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m qtopt_torchrl.analysis", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    plot = sub.add_parser("plot", help="one PNG per figure of the runs under DIR")
    plot.add_argument("dir", type=Path, help="a sweep directory, a run directory, or any directory of runs")
    plot.add_argument("--out", type=Path, default=None, help="directory for the PNGs (default: DIR)")
    plot.add_argument("--title", default=None, help="title (and file name) for runs without an experiment_name")
    tab = sub.add_parser("table", help="a markdown table per figure of the runs under DIR")
    tab.add_argument("dir", type=Path)
    tab.add_argument("--threshold", type=float, default=None, help="return for 'frames to threshold' (default: the env's solved threshold)")
    args = parser.parse_args(argv)
    with main_guard():
        if args.command == "table":  # which of the sweep's jobs are done, partial or missing
            print(format_status(sweep_status(args.dir), args.dir) + "\n")
        found = scan(args.dir)
        _report(found)
        for figure, curves in sorted(group_runs(found.runs).items()):
            if args.command == "plot":
                name = args.title if figure == "runs" and args.title else figure
                out = plot_figure(curves, (args.out or args.dir) / f"{name}.png", name)
                print(f"wrote {out} ({sum(len(r) for r in curves.values())} runs, {len(curves)} curves)")
            else:
                runs = [r for rs in curves.values() for r in rs]
                threshold = args.threshold if args.threshold is not None else default_threshold(runs)
                print(f"### {figure}\n\n{table(curves, threshold)}\n")


if __name__ == "__main__":
    main()
