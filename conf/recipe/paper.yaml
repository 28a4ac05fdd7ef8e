# @package _global_
# The paper's QT-Opt schedule, as the project ran it before the tuned schedule: every figure (conf/experiment/*.yaml) and
# every paper variant (vanilla, pal, per, noisy, ...) trains with it, whatever conf/config.yaml's defaults say.
# tests/test_figure_configs.py checks that the figures' resolved configs stay as recorded.
gamma: 0.9                  # QT-Opt's discount
optim:
  lr: 3.0e-4                # Adam learning rate of the critic
target:
  tau: 0.005                # Polyak step of theta1
training:
  updates_per_rollout: 32   # the paper's 32 gradient steps per ended episode of each env
data:
  warmup_frames: 1500       # random frames before the CEM policy acts (data=mixed and offline set 0 after this)
  rollout_frames: null      # one complete episode per rollout (the updates follow each ended episode)
