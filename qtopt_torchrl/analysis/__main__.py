"""Figures and tables of a sweep (or of any directory of runs).

    python -m qtopt_torchrl.analysis plot DIR [--out DIR] [--metric return|reward_per_step] [--title FIGURE]
        one PNG per figure and env: <experiment>_<env>[_s<scale>]_<budget>.png
    python -m qtopt_torchrl.analysis table DIR [--threshold R] [--metric ...]
        the sweep's jobs done / partial / missing, then a markdown table per figure and env
    python -m qtopt_torchrl.analysis compare DIR "A > B [final|auc]" ["A ~ B auc" ...]
        each claim about two curves of a figure decided by their seed ranges (``analysis.verdicts``)
    any of them with --curves 'LABEL,LABEL': only those curves (--title fig4_per: under another figure's name)

Runs are grouped by their resolved configs (``experiment_name``, env and budget into figures, then
every varying value but the seed into curves); seeds are averaged by frame. Failed, unfinished and
duplicate-seed runs are listed on stderr and never averaged in; what is there is still plotted.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from qtopt_torchrl.analysis.curves import (
    METRICS,
    default_threshold,
    figure_filename,
    group_runs,
    plot_figure,
    scan,
    table,
)
from qtopt_torchrl.analysis.verdicts import judge, parse_claim
from qtopt_torchrl.cli import main_guard
from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.sweeps import format_status, sweep_status


def _report(found, include_unfinished: bool) -> None:
    for path, error in found.failed:
        print(f"failed run (not plotted): {path}: {error}", file=sys.stderr)
    for path in found.missing:
        print(f"unfinished run (no eval.csv, not plotted): {path}", file=sys.stderr)
    for run in found.unfinished:
        what = "plotted as its own dashed curve" if include_unfinished else "not plotted; --unfinished draws it apart"
        print(f"unfinished run (evaluated to {run.frames[-1]} of {run.budget} frames, no final_eval.json; {what}): "
              f"{run.path}", file=sys.stderr)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m qtopt_torchrl.analysis", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    plot = sub.add_parser("plot", help="one PNG per figure and env of the runs under DIR")
    plot.add_argument("dir", type=Path, help="a sweep directory, a run directory, or any directory of runs")
    plot.add_argument("--out", type=Path, default=None, help="directory for the PNGs (default: DIR)")
    plot.add_argument("--title", default=None,
                      help="the figure's name for its title and file name (default: its experiment_name; e.g. fig4_per "
                      "for Fig. 5's PER and vanilla runs, which are Fig. 4's Reacher panel)")
    tab = sub.add_parser("table", help="a markdown table per figure and env of the runs under DIR")
    tab.add_argument("dir", type=Path)
    tab.add_argument("--threshold", type=float, default=None, help="return for 'frames to threshold' (default: the env's solved threshold)")
    compare = sub.add_parser("compare", help="decide claims about two curves by their seed ranges")
    compare.add_argument("dir", type=Path)
    compare.add_argument("claims", nargs="+", help="'A > B [final|auc]' or 'A ~ B [final|auc]', A and B curve labels")
    for p in (plot, tab, compare):
        p.add_argument("--curves", default=None,
                       help="comma-separated curve labels to keep (default: all; e.g. 'per online,vanilla online')")
        p.add_argument("--metric", choices=tuple(METRICS), default="return",
                       help="the evaluation's episode return (default) or its reward per step (the paper's y-axis)")
        p.add_argument("--unfinished", action="store_true",
                       help="also show unfinished runs, as curves of their own (never averaged with finished ones)")
    args = parser.parse_args(argv)
    with main_guard():
        claims = [parse_claim(text) for text in args.claims] if args.command == "compare" else []
        judged = set()
        if args.command == "table":  # which of the sweep's jobs are done, partial or missing
            print(format_status(sweep_status(args.dir), args.dir) + "\n")
        found = scan(args.dir)
        _report(found, args.unfinished)
        runs = found.runs + (found.unfinished if args.unfinished else [])
        if not runs:
            raise ConfigError(f"no finished run under {args.dir} ({len(found.unfinished)} unfinished: pass --unfinished)")
        duplicates = []
        grouped = group_runs(runs, duplicates)
        for kept, dropped in duplicates:
            print(f"duplicate seed {kept.config.get('seed')} in one curve (counted once, from {kept.path}): "
                  f"{dropped.path}", file=sys.stderr)
        if args.curves:
            keep = [label.strip() for label in args.curves.split(",") if label.strip()]
            known = {label for curves in grouped.values() for label in curves}
            unknown = [label for label in keep if label not in known]
            if unknown:
                raise ConfigError(f"--curves: no curve {', '.join(map(repr, unknown))} under {args.dir}; its curves: "
                                  f"{', '.join(sorted(known))}")
            grouped = {f: {k: v for k, v in c.items() if k in keep} for f, c in grouped.items()}
            grouped = {f: c for f, c in grouped.items() if c}
        if args.command == "plot" and args.title and len(grouped) > 1:
            raise ConfigError(f"--title names one figure; {args.dir} holds {len(grouped)}: {', '.join(sorted(grouped))}")
        for figure, curves in sorted(grouped.items()):
            members = [r for rs in curves.values() for r in rs]
            if args.command == "plot":
                name = args.title or figure
                out = plot_figure(curves, (args.out or args.dir) / figure_filename(name, members, args.metric), name,
                                  args.metric, root=str(args.dir))
                print(f"wrote {out} ({len(members)} runs, {len(curves)} curves)")
            elif args.command == "compare":  # each claim in the figures that have both of its curves
                here = [c for c in claims if {c.a, c.b} <= set(curves)] if len(grouped) > 1 else claims
                if here:
                    print(f"### {figure}")
                for claim in here:
                    print(judge(claim, curves, args.metric))
                    judged.add(claim)
            else:
                threshold = args.threshold if args.threshold is not None else default_threshold(members)
                print(f"### {figure}\n\n{table(curves, threshold, args.metric)}\n")
        for claim in claims:
            if claim not in judged:
                raise ConfigError(f"no figure under {args.dir} has both curves of '{claim}': see "
                                  f"'python -m qtopt_torchrl.analysis table {args.dir}' for the curve labels")


if __name__ == "__main__":
    main()
