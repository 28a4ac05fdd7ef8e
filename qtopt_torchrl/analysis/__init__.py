"""Analysis: read runs, group them into figures and curves, smooth, plot and tabulate."""
from qtopt_torchrl.analysis.curves import (
    RunCurve,
    aggregate,
    group_runs,
    load_run,
    plot_figure,
    scan,
    smooth,
    table,
)

__all__ = ["RunCurve", "aggregate", "group_runs", "load_run", "plot_figure", "scan", "smooth", "table"]
