# @package _global_
# lean_proposal (its schedule, its memory-and-proposal target search, its acting CEM started at the proposal with
# std 0.05) with DDPG's critic (agent=qtopt_late_action: the action enters the second hidden layer), so that each
# candidate action of a max costs about a sixtieth of the first-layer critic's: 0.241 GFLOP a frame on Reacher
# against lean_proposal's 0.643 and tuned_v1's 6.718 (`benchmarks/bench_frame.py --count-only`). A candidate of the
# study of docs/learning.md, not yet trained.
defaults:
  - lean_proposal           # every key of lean_proposal, then these
  - override /agent: qtopt_late_action
  - _self_
