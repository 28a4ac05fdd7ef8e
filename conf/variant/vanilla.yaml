# @package _global_
# Vanilla QT-Opt as the paper trains it: the defaults of every group (uniform replay, Huber loss, epsilon-greedy
# 0.02) with the paper's schedule (conf/recipe/paper.yaml).
defaults:
  - override /recipe: paper  # the paper's schedule (conf/recipe/paper.yaml)
variant_name: vanilla  # curve name in the experiment plots
