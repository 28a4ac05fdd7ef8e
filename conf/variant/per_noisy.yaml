# @package _global_
# Prioritized replay and noisy nets together (the paper's integrated agents, Figs. 6-7).
defaults:
  - override /recipe: paper  # the paper's schedule (conf/recipe/paper.yaml)
  - override /replay: per
  - override /exploration: noisy
variant_name: per_noisy  # curve name in the experiment plots
