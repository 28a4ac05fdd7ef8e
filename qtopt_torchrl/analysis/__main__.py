"""``python -m qtopt_torchrl.analysis plot DIR [--out FILE] [--title T]``: learning curves of the runs under DIR."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from qtopt_torchrl.analysis.curves import find_runs, group_runs, load_run, plot_groups
from qtopt_torchrl.cli import main_guard
from qtopt_torchrl.errors import ConfigError


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m qtopt_torchrl.analysis", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    plot = sub.add_parser("plot", help="one PNG of the runs under DIR, grouped over seeds")
    plot.add_argument("dir", type=Path, help="a run directory or a directory of runs (a sweep)")
    plot.add_argument("--out", type=Path, default=None, help="PNG path (default: DIR/curves.png)")
    plot.add_argument("--title", default=None, help="figure title (default: DIR's name)")
    args = parser.parse_args(argv)
    with main_guard():
        paths = find_runs(args.dir)
        if not paths:
            raise ConfigError(f"no run (a directory with eval.csv) under {args.dir}")
        runs = [load_run(p) for p in paths]
        out = plot_groups(group_runs(runs), args.out or args.dir / "curves.png", args.title or args.dir.name)
        print(f"wrote {out} ({len(runs)} runs)")


if __name__ == "__main__":
    sys.exit(main())
