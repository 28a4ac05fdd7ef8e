# @package _global_
# Figure 5 of the paper: PAL, PER and vanilla QT-Opt on ReacherBulletEnv-v0, on-policy (top) and mixed (bottom).
# Paper settings: 300k frames, seeds 133156, 254306, 369070, PAL alpha 0.5 (conf/variant/pal.yaml),
# PER alpha 0.5 / beta 0.4 -> 1. Mixed runs read datasets/reacher-online (see the README recipe).
# Run: python run.py -m experiment=fig5_pal [frames_scale=0.1] [hydra/launcher=joblib threads=1]
defaults:
  - override /recipe: paper  # the paper's schedule, whatever the variant
  - override /variant: vanilla  # the base of every job (a swept variant replaces it)
  - override /env: reacher
experiment_name: fig5_pal   # groups this sweep's runs into one figure
total_frames: ${scale_frames:${env.paper_frames},${frames_scale}}  # the paper's budget for the env, times frames_scale
data:
  offline_path: datasets/${env.name}-online  # mixed-data runs read the buffer of a full online run on this env
hydra:
  sweeper:
    params:
      variant: pal,per,vanilla
      data: online,mixed
      seed: 133156,254306,369070
