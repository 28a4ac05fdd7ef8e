# @package _global_
# Vanilla QT-Opt: the defaults of every group (uniform replay, Huber loss, epsilon-greedy 0.02).
variant_name: vanilla  # curve name in the experiment plots
