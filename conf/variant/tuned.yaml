# @package _global_
# The project's default: QT-Opt (scalar critic, CEM argmax, uniform replay, Huber loss, epsilon-greedy 0.02)
# trained with the tuned schedule (conf/recipe/tuned.yaml). Not one of the paper's curves.
variant_name: tuned  # curve name in the experiment plots
