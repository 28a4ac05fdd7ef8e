# @package _global_
# Figure 2 (top) of the paper: training efficiency against the gradient batch size, QT-Opt on-policy on
# ReacherBulletEnv-v0 (training buffer = Bellman batch = gradient batch, as the paper then fixes).
# Paper settings: 300k frames, seed 0. The batch sizes are not printed in the paper: 64, 128, 256, 512 here.
# The bottom panel (training-buffer sizes at batch 256) is conf/experiment/fig2_buffer_sizes.yaml.
# Run: python run.py -m experiment=fig2_batch_sizes [frames_scale=0.1] [hydra/launcher=joblib threads=1]
defaults:
  - override /recipe: paper  # the paper's schedule, whatever the variant
  - override /variant: vanilla  # the base of every job (a swept variant replaces it)
  - override /env: reacher
experiment_name: fig2_batch_sizes  # groups this sweep's runs into one figure
total_frames: ${scale_frames:${env.paper_frames},${frames_scale}}  # the paper's budget for the env, times frames_scale
seed: 0                     # the paper's seed for this figure
hydra:
  sweeper:
    params:
      batch_size: 64,128,256,512
