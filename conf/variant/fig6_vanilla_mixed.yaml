# @package _global_
# Figure 6: vanilla QT-Opt on mixed data.
defaults:
  - override /data: mixed
variant_name: vanilla_mixed  # curve name in the experiment plots
