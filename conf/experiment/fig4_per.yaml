# @package _global_
# Figure 4 of the paper: PER against vanilla QT-Opt, online and mixed, on the five PyBullet tasks.
# Paper settings: 300k frames Reacher, 1M HalfCheetah/Hopper/Walker2D, 839,680 Ant; seeds 133156,
# 254306, 369070 (Reacher; the other panels used one seed); PER alpha 0.5, beta 0.4 -> 1.
# Mixed runs read datasets/<env>-online (the buffer of a full online run per env; see the README recipe).
# Run: python run.py -m experiment=fig4_per [frames_scale=0.1] [hydra.sweeper.params.env=reacher]
defaults:
  - override /recipe: paper  # the paper's schedule, whatever the variant
  - override /variant: vanilla  # the base of every job (a swept variant replaces it)
experiment_name: fig4_per   # groups this sweep's runs into one figure
total_frames: ${scale_frames:${env.paper_frames},${frames_scale}}  # the paper's budget for the env, times frames_scale
data:
  offline_path: datasets/${env.name}-online  # mixed-data runs read the buffer of a full online run on this env
hydra:
  sweeper:
    params:
      env: reacher,halfcheetah,ant,hopper,walker2d
      variant: per,vanilla
      data: mixed,online
      seed: 133156,254306,369070
