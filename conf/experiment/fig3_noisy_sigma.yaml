# @package _global_
# Figure 3 of the paper: noisy QT-Opt with initial sigma 0.005, 0.01, 0.001, 0.05 on ReacherBulletEnv-v0,
# on-policy (top) and mixed (bottom).
# Paper settings: 2/3 of a full run (200k frames), seeds 133156, 254306, 369070; mixed data from a full
# online run's buffer. Deviation: none. Mixed runs read datasets/reacher-online (make it with the recipe
# in the README, or pass data.offline_path=...).
# Run: python run.py -m experiment=fig3_noisy_sigma [frames_scale=0.1]
defaults:
  - override /recipe: paper  # the paper's schedule, whatever the variant
  - override /env: reacher
  - override /variant: noisy
experiment_name: fig3_noisy_sigma  # groups this sweep's runs into one figure
total_frames: ${scale_frames:200000,${frames_scale}}  # the paper's budget for the env, times frames_scale
data:
  offline_path: datasets/${env.name}-online  # mixed-data runs read the buffer of a full online run on this env
hydra:
  sweeper:
    params:
      exploration.sigma_init: 0.005,0.01,0.001,0.05
      data: online,mixed
      seed: 133156,254306,369070
