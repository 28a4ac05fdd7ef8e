# @package _global_
# QT-Opt with the PAL loss and uniform replay (paper section 3.2), at the paper's alpha = 0.5.
defaults:
  - override /recipe: paper  # the paper's schedule (conf/recipe/paper.yaml)
  - override /loss: pal
loss:
  alpha: 0.5                # the paper's PAL exponent (Fujimoto et al.'s default is 0.4)
variant_name: pal  # curve name in the experiment plots
