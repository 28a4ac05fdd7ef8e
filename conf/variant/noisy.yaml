# @package _global_
# QT-Opt with a noisy last layer instead of epsilon-greedy (paper section 3.3).
defaults:
  - override /exploration: noisy
variant_name: noisy  # curve name in the experiment plots
