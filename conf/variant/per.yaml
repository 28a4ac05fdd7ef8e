# @package _global_
# QT-Opt with prioritized replay on the data buffer(s) (paper section 3.1).
defaults:
  - override /recipe: paper  # the paper's schedule (conf/recipe/paper.yaml)
  - override /replay: per
variant_name: per  # curve name in the experiment plots
