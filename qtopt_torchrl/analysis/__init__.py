"""Analysis: read runs, aggregate over seeds, smooth and plot the paper's curves."""
from qtopt_torchrl.analysis.curves import RunCurve, find_runs, group_runs, load_run, plot_groups, smooth

__all__ = ["RunCurve", "find_runs", "group_runs", "load_run", "plot_groups", "smooth"]
