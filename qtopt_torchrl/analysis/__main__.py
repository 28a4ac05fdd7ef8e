"""Figures and tables of a sweep (or of any directory of runs).

    python -m qtopt_torchrl.analysis plot DIR [--out DIR] [--metric return|reward_per_step] [--title FIGURE]
        one PNG per figure and env: <experiment>_<env>[_s<scale>]_<budget>.png
    python -m qtopt_torchrl.analysis table DIR [--threshold R] [--metric ...]
        the sweep's jobs done / partial / missing, then a markdown table per figure and env, and its rliable
        aggregates (IQM over seeds with bootstrap intervals, ``analysis.statistics``)
    python -m qtopt_torchrl.analysis compare DIR "A > B [MEASURE]" ["A ~ B auc [within M]" ...] ["A - B > C - D auc" ...]
        each claim about two curves (or two gains) of a figure decided by their seeds, at a one-sided Mann-Whitney
        p <= 0.05 that also stands the runs' own evaluation noise (``analysis.verdicts``, ``analysis.noise``),
        with the interval of the difference; MEASURE: final (default), auc, reach=V, rise=V0:V1, steady@FRAMES;
        --family FILE appends the claims' one-sided tests to FILE
    python -m qtopt_torchrl.analysis family FILE
        what the claims gathered in FILE (by one or more compare commands) decide beyond chance: their tests,
        decisions, the decisions chance alone would give, and those that survive Holm's and Benjamini-Hochberg's
        corrections
    any of them with --curves 'LABEL,LABEL': only those curves (--title fig4_per: under another figure's name)
    any of them with several DIRs and --title FIGURE: their runs as one figure (Fig. 6's vanilla curves are
        Fig. 5's runs: plot docs/data/fig6_integrated docs/data/fig5_pal --title fig6_integrated --curves ...)
    any of them with --frames N: runs of a larger budget cut at N frames, judged on their curve there (Fig. 3's
        200k-frame noisy runs against Fig. 5's 300k-frame vanilla ones)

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
    SweepScan,
    cut_at,
    default_threshold,
    figure_filename,
    frames_text,
    group_runs,
    plot_figure,
    scan,
    table,
)
from qtopt_torchrl.analysis.statistics import Family, scores_table
from qtopt_torchrl.analysis.verdicts import ALPHA, judge, parse_claim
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


def _is_claim(text: str) -> bool:
    return " > " in text or " ~ " in text


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m qtopt_torchrl.analysis", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    plot = sub.add_parser("plot", help="one PNG per figure and env of the runs under DIR")
    plot.add_argument("dirs", type=Path, nargs="+", metavar="dir",
                      help="a sweep directory, a run directory, or any directory of runs (several: with --title)")
    plot.add_argument("--out", type=Path, default=None, help="directory for the PNGs (default: the first DIR)")
    plot.add_argument("--title", default=None,
                      help="the figure's name for its title and file name (default: its experiment_name; e.g. fig4_per "
                      "for Fig. 5's PER and vanilla runs, which are Fig. 4's Reacher panel)")
    tab = sub.add_parser("table", help="a markdown table per figure and env of the runs under DIR")
    tab.add_argument("dirs", type=Path, nargs="+", metavar="dir")
    tab.add_argument("--threshold", type=float, default=None, help="return for 'frames to threshold' (default: the env's solved threshold)")
    compare = sub.add_parser("compare", help="decide claims about two curves by their seed ranges")
    compare.add_argument("items", nargs="+", metavar="DIR... CLAIM",
                         help="one or more directories (several: with --title), then the claims: 'A > B [MEASURE]' "
                         "or 'A ~ B [MEASURE]', A and B curve labels or gains 'X - Y'; MEASURE: final (default), auc, "
                         "reach=V, rise=V0:V1 (frames; fewer is ahead), steady@FRAMES (mean change between evaluations)")
    compare.add_argument("--family", type=Path, default=None, metavar="FILE",
                         help="append each claim's one-sided tests to FILE, for 'analysis family FILE'")
    family = sub.add_parser("family", help="what the claims gathered by compare --family decide beyond chance")
    family.add_argument("file", type=Path)
    for p in (plot, tab, compare):
        p.add_argument("--curves", default=None,
                       help="comma-separated curve labels to keep (default: all; e.g. 'per online,vanilla online')")
        p.add_argument("--metric", choices=tuple(METRICS), default="return",
                       help="the evaluation's episode return (default) or its reward per step (the paper's y-axis)")
        p.add_argument("--frames", type=int, default=None,
                       help="cut runs of a larger budget at this many frames (their 'final': the curve's last value there)")
        p.add_argument("--unfinished", action="store_true",
                       help="also show unfinished runs, as curves of their own (never averaged with finished ones)")
    for p in (tab, compare):
        p.add_argument("--title", default=None, help="with several DIRs: all their runs as one figure of this name (see plot)")
    args, extra = parser.parse_known_args(argv)  # (positionals after an option come back as extra)
    if extra and (args.command != "compare" or any(e.startswith("-") for e in extra)):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if args.command == "compare":  # (a claim has ' > ' or ' ~ ' in it; a directory does not)
        args.items += extra
        args.dirs = [Path(i) for i in args.items if not _is_claim(i)]
        args.claims = [i for i in args.items if _is_claim(i)]
    with main_guard():
        if args.command == "family":
            print(Family.read(args.file, ALPHA).summary())
            return
        if args.command == "compare" and not (args.dirs and args.claims):
            raise ConfigError("compare takes a directory, then claims such as 'per mixed > vanilla mixed auc'")
        claims = [parse_claim(text) for text in args.claims] if args.command == "compare" else []
        judged = set()
        dirs = args.dirs
        where = " ".join(map(str, dirs))
        if len(dirs) > 1 and not args.title:
            raise ConfigError(f"several directories ({where}) make one figure: name it with --title FIGURE")
        if args.command == "table":  # which of the sweep's jobs are done, partial or missing
            for d in dirs:
                print(format_status(sweep_status(d), d) + "\n")
        scans = [scan(d) for d in dirs]
        found = SweepScan(*(sum((getattr(f, name) for f in scans), []) for name in ("runs", "failed", "missing", "unfinished")))
        _report(found, args.unfinished)
        runs = found.runs + (found.unfinished if args.unfinished else [])
        if not runs:
            raise ConfigError(f"no finished run under {where} ({len(found.unfinished)} unfinished: pass --unfinished)")
        if args.frames is not None:
            if args.frames <= 0:
                raise ConfigError(f"--frames={args.frames}: give a positive number of frames (e.g. --frames 200000)")
            runs = [cut_at(run, args.frames) for run in runs]
        if len(dirs) > 1:  # one figure: the runs' own experiments are the directories' business, not the figure's
            for run in runs:
                run.config["experiment_name"] = args.title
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
                raise ConfigError(f"--curves: no curve {', '.join(map(repr, unknown))} under {where}; its curves: "
                                  f"{', '.join(sorted(known))}")
            grouped = {f: {k: v for k, v in c.items() if k in keep} for f, c in grouped.items()}
            grouped = {f: c for f, c in grouped.items() if c}
        if args.command == "plot" and args.title and len(grouped) > 1:
            raise ConfigError(f"--title names one figure; {where} holds {len(grouped)}: {', '.join(sorted(grouped))}")
        for figure, curves in sorted(grouped.items()):
            members = [r for rs in curves.values() for r in rs]
            if args.command == "plot":
                name = args.title or figure
                out = plot_figure(curves, (args.out or dirs[0]) / figure_filename(name, members, args.metric), name,
                                  args.metric, root=where)
                print(f"wrote {out} ({len(members)} runs, {len(curves)} curves)")
            elif args.command == "compare":  # each claim in the figures that have both of its curves
                here = [c for c in claims if c.labels <= set(curves)] if len(grouped) > 1 else claims
                if here:
                    print(f"### {figure}")
                for claim in here:
                    judgement = judge(claim, curves, args.metric)
                    print(judgement)
                    if args.family:
                        # (a claim judged on a cut is another test than on the whole runs)
                        cut = f" at {frames_text(args.frames)}" if args.frames is not None else ""
                        Family.append(args.family, judgement.tests(f"{args.title or figure}{cut}"))
                    judged.add(claim)
            else:
                threshold = args.threshold if args.threshold is not None else default_threshold(members)
                print(f"### {figure}\n\n{table(curves, threshold, args.metric)}\n\n{scores_table(curves, args.metric)}\n")
        for claim in claims:
            if claim not in judged:
                raise ConfigError(f"no figure under {where} has both curves of '{claim}': see "
                                  f"'python -m qtopt_torchrl.analysis table {where}' for the curve labels")


if __name__ == "__main__":
    main()
