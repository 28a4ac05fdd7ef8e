# @package _global_
# The default schedule (conf/config.yaml's defaults list): today tuned_v1's (conf/recipe/tuned_v1.yaml), until the
# lean recipe (conf/recipe/lean.yaml) has matched it on the three seeds (docs/learning.md).
defaults:
  - tuned_v1
