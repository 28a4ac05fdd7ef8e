# @package _global_
# QT-Opt with a noisy last layer instead of epsilon-greedy (paper section 3.3).
defaults:
  - override /recipe: paper  # the paper's schedule (conf/recipe/paper.yaml)
  - override /exploration: noisy
variant_name: noisy  # curve name in the experiment plots
