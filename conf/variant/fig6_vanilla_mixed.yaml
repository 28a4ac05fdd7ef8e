# @package _global_
# Figure 6: vanilla QT-Opt on mixed data.
defaults:
  - override /recipe: paper  # the paper's schedule (conf/recipe/paper.yaml)
  - override /data: mixed
variant_name: vanilla_mixed  # curve name in the experiment plots
