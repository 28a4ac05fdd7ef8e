# @package _global_
# The lean recipe (conf/recipe/lean.yaml: its schedule, its target search and its wide acting CEM, 64 / 8 / 4 with
# the raw refit) with a learned proposal, Amortized Q-learning's (Van de Wiele et al. 2020;
# qtopt_torchrl/modules/search.py):
# - the Bellman target's candidates add the proposal's action mu(s') and the local draws around it (12 critic
#   evaluations per next state: remembered, mu, 6 local, 4 uniform); after each target the proposal takes one Adam
#   step toward the chosen actions;
# - acting starts each state's CEM at mu(s), a local refinement (std 0.05 half-widths) around an action that varies
#   smoothly across states, where lean's argmax over the whole box of a noisy critic picks erratic ones
#   (docs/learning.md, sections 9-11).
defaults:
  - lean                    # every key of the lean recipe, then these
  - _self_
cem:                        # acting: lean's 64 / 8 / 4 with the raw refit, started at the proposal
  start: proposal           # each state's first Gaussian is centred on mu(s), itself a first-round candidate
  init_std: 0.05            # half-widths of the box around it: a local refinement (0.2, the first runs', acted 0.6-1.2 worse on the same critics: docs/learning.md 11)
search:                     # the target's max: lean's memory search plus the proposal
  kind: proposal            # remembered + mu(s') + 6 local around mu(s') + 4 uniform; mu regressed onto the best
  local_samples: 6          # (8 and a [256, 256] proposal scored 18.99 on Reacher seed 133156 at 0.788 GFLOP a frame, 8.5x less than tuned_v1; these sizes: 0.643, 10.45x less)
  proposal_hidden: [128, 128]  # the proposal network's hidden layers
