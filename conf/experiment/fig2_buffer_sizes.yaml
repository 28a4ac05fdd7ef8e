# @package _global_
# Figure 2 (bottom) of the paper: training efficiency against the training-buffer size, QT-Opt on-policy on
# ReacherBulletEnv-v0 at the paper's batch of 256 (Bellman batch = gradient batch = 256). The paper's finding:
# "the closer to the Bellman-update batch size the better"; its sizes are not printed: 256 (one batch, the
# paper's choice and this project's default) to 64 batches here. Paper settings: 300k frames, seed 0.
# Run: python run.py -m experiment=fig2_buffer_sizes [frames_scale=0.1] [hydra/launcher=joblib threads=1]
defaults:
  - override /recipe: paper  # the paper's schedule, whatever the variant
  - override /variant: vanilla
  - override /env: reacher
experiment_name: fig2_buffer_sizes  # its own figure beside fig2_batch_sizes (the paper's two panels)
total_frames: ${scale_frames:${env.paper_frames},${frames_scale}}  # the paper's budget for the env, times frames_scale
seed: 0                     # the paper's seed for this figure
batch_size: 256             # the paper's Bellman and gradient batch, against which the training buffer is sized
hydra:
  sweeper:
    params:
      training.buffer_size: 256,1024,4096,16384
