# @package _global_
# Figure 6: Q2R-Opt with PER and noisy nets (sigma 0.05), mixed data.
defaults:
  - override /recipe: paper  # the paper's schedule (conf/recipe/paper.yaml)
  - override /agent: q2r_opt
  - override /replay: per
  - override /exploration: noisy
  - override /data: mixed
exploration:
  sigma_init: 0.05          # the paper's sigma for mixed training
variant_name: q2r_per_noisy_mixed  # curve name in the experiment plots
