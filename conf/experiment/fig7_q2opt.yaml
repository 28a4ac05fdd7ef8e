# @package _global_
# Figure 7 of the paper: Q2R-Opt and Q2F-Opt each with noisy nets, PER, and both, mixed, on ReacherBulletEnv-v0.
# Paper settings: 300k frames, seeds 133156, 254306, 369070; noisy sigma 0.05 (mixed).
# Run: python run.py -m experiment=fig7_q2opt [frames_scale=0.1]
defaults:
  - override /recipe: paper  # the paper's schedule, whatever the variant
  - override /variant: vanilla  # the base of every job (a swept variant replaces it)
  - override /env: reacher
  - override /data: mixed
experiment_name: fig7_q2opt # groups this sweep's runs into one figure
total_frames: ${scale_frames:${env.paper_frames},${frames_scale}}  # the paper's budget for the env, times frames_scale
exploration:
  sigma_init: 0.05          # the paper's noise std for mixed training
data:
  offline_path: datasets/${env.name}-online  # mixed-data runs read the buffer of a full online run on this env
hydra:
  sweeper:
    params:
      agent: q2f_opt,q2r_opt
      variant: noisy,per,per_noisy
      seed: 133156,254306,369070
