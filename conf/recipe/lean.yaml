# @package _global_
# tuned_v1's schedule (SAC's update ratio, learning rate, Polyak step and warm-up, gamma 0.98, TD3's target
# smoothing) at about a tenth of its compute per frame, searching the whole action box (docs/learning.md,
# "A default that is cheap and general"):
# - the Bellman target's max over actions remembers each transition's best action from the last time it was
#   sampled and searches around it (13 critic evaluations per next state against tuned_v1's 192);
# - acting searches the whole box: a CEM that starts wide (std 1) and refits to its draws before the clip, so it
#   reaches the box's faces and corners (tuned_v1's narrow CEM cannot leave the centre: tests/test_cem.py).
gamma: 0.98                 # a longer horizon than QT-Opt's 0.9
optim:
  lr: 7.3e-4                # Adam learning rate of the critic (SAC's, rl-zoo)
target:
  tau: 0.02                 # Polyak step of theta1 (SAC's, rl-zoo)
training:
  updates_per_rollout: 150  # gradient steps per rollout of 150 frames of each env: one per frame (SAC's ratio)
data:
  warmup_frames: 10000      # random frames before the CEM policy acts (data=mixed and offline set 0 after this)
  rollout_frames: 150       # rollouts of 150 frames of each env, whatever the episodes' lengths
cem:                        # acting: a CEM over the whole box (64 / 8 / 4 from std 1, raw refit)
  num_samples: 64           # candidate actions per state and round
  num_elites: 8             # best candidates the Gaussian is refit to
  num_iterations: 4         # rounds: enough for the std-1 start to reach an 8-D corner
  init_std: 1.0             # the whole box (half-widths)
  refit: raw                # to the elites' draws before the clip: the mean may pass a face, so corners are reached
search:                     # the target's max: around each transition's remembered best action, plus uniform draws
  kind: memory              # qtopt_torchrl/modules/search.py
  local_samples: 8          # candidates around the remembered action
  local_std: 0.1            # their std in half-widths of the box
  uniform_samples: 4        # candidates uniform over the box
stabilizers:                # TD3's target smoothing, as tuned_v1
  target_noise: ${scalar_critic_only:${agent.critic},0.2}  # std of the Gaussian on the target's a* in half-widths (0 for Q2R-/Q2F-Opt)
