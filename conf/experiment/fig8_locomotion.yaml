# @package _global_
# Figure 8 of the paper: QT-Opt, Q2R-Opt and Q2F-Opt, each with and without PER, mixed, on Ant,
# HalfCheetah, Hopper and Walker2D.
# Paper settings: 1M frames (Ant 839,680), seed 254306 only, no tuning. Mixed runs read datasets/<env>-online.
# Run: python run.py -m experiment=fig8_locomotion [frames_scale=0.1]
defaults:
  - override /recipe: paper  # the paper's schedule, whatever the variant
  - override /variant: vanilla  # the base of every job (a swept variant replaces it)
  - override /data: mixed
experiment_name: fig8_locomotion  # groups this sweep's runs into one figure
total_frames: ${scale_frames:${env.paper_frames},${frames_scale}}  # the paper's budget for the env, times frames_scale
seed: 254306                # the paper's seed for this figure
data:
  offline_path: datasets/${env.name}-online  # mixed-data runs read the buffer of a full online run on this env
hydra:
  sweeper:
    params:
      env: ant,halfcheetah,hopper,walker2d
      agent: qtopt,q2r_opt,q2f_opt
      variant: per,vanilla
