# @package _global_
# Figure 6 of the paper: the integrated agents on ReacherBulletEnv-v0: PER + noisy Q2R-Opt and Q2F-Opt
# (mixed), vanilla QT-Opt (mixed) and vanilla QT-Opt (on-policy).
# Paper settings: 300k frames, seeds 133156, 254306, 369070; noisy sigma 0.05 in mixed training.
# The four curves are not a product of options: each is one conf/variant file (fig6_*).
# Run: python run.py -m experiment=fig6_integrated [frames_scale=0.1]
defaults:
  - override /recipe: paper  # the paper's schedule, whatever the variant
  - override /variant: vanilla  # the base of every job (a swept variant replaces it)
  - override /env: reacher
experiment_name: fig6_integrated  # groups this sweep's runs into one figure
total_frames: ${scale_frames:${env.paper_frames},${frames_scale}}  # the paper's budget for the env, times frames_scale
data:
  offline_path: datasets/${env.name}-online  # mixed-data runs read the buffer of a full online run on this env
hydra:
  sweeper:
    params:
      variant: fig6_q2r_per_noisy_mixed,fig6_q2f_per_noisy_mixed,fig6_vanilla_mixed,vanilla
      seed: 133156,254306,369070
