# @package _global_
# tuned_v1: the tuned schedule (docs/learning.md), the default until December 2026, kept by this name so that
# every comparison with it can be run again: SAC's update ratio, learning rate, Polyak step and warmup
# on QT-Opt's critic and CEM, with a longer horizon (it breaks the paper schedule's plateau on Reacher: section 6),
# a CEM that starts narrow (7e) and TD3's target smoothing (7h).
gamma: 0.98                 # a longer horizon than QT-Opt's 0.9 (150-step episodes)
optim:
  lr: 7.3e-4                # Adam learning rate of the critic (SAC's, rl-zoo)
target:
  tau: 0.02                 # Polyak step of theta1 (SAC's, rl-zoo)
training:
  updates_per_rollout: 150  # gradient steps per rollout of 150 frames of each env: one per frame (SAC's ratio), whatever the episodes' lengths
data:
  warmup_frames: 10000      # random frames before the CEM policy acts (data=mixed and offline set 0 after this)
  rollout_frames: 150       # rollouts of 150 frames of each env (Reacher: its episodes, as the paper's rollouts there)
cem:                        # a CEM that starts narrow (docs/learning.md 7e: 16.10 -> 17.89 over the 3 seeds at 300k)
  num_iterations: 3         # sample-score-refit rounds (the paper's 2 reach no further from the narrow start)
  init_std: 0.1             # initial std in half-widths of the box around its centre (the paper's 1.0 samples all of it)
stabilizers:                # TD3's target smoothing (docs/learning.md 7h: 17.89 -> 18.72 over the 3 seeds at 300k)
  target_noise: ${scalar_critic_only:${agent.critic},0.2}  # std of the Gaussian on the target's a* in half-widths of the box (TD3's 0.2, clip 0.5); 0 for Q2R-/Q2F-Opt, whose losses do not smooth
