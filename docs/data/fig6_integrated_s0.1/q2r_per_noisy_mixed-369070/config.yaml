experiment_name: fig6_integrated
variant_name: q2r_per_noisy_mixed
frames_scale: 0.1
seed: 369070
total_frames: 30000
batch_size: 256
gamma: 0.9
device: auto
resume: false
threads: 1
cem:
  num_samples: 64
  num_elites: 6
  num_iterations: 2
  init_std: 1.0
  std_floor: 0.01
collector:
  num_envs: 1
  kind: vector
precision:
  cem: auto
  compile: false
target:
  tau: 0.005
  lag: 100
optim:
  lr: 0.0003
  max_grad_norm: 10.0
training:
  gpb: 1
  buffer_size: null
  updates_per_rollout: 32
eval:
  interval_frames: 2048
  episodes: 10
  final_episodes: 100
checkpoint:
  interval_frames: 50000
logging:
  tensorboard: true
  progress: false
env:
  name: reacher
  id: ReacherBulletEnv-v0
  max_episode_steps: 150
  paper_frames: 300000
agent:
  name: q2r_opt
  critic: qr
  hidden_sizes:
  - 256
  - 256
  num_quantiles: 100
  risk: neutral
  risk_eta: 0.0
loss:
  name: huber
  kappa: 1.0
replay:
  name: per
  capacity: 500000
  prioritize: data
  alpha: 0.5
  beta_start: 0.4
  beta_end: 1.0
  eps: 1.0e-06
exploration:
  name: noisy
  sigma_init: 0.05
  epsilon: 0.0
data:
  mode: mixed
  offline_path: datasets/reacher-online
  online_fraction:
    start: 0.0
    end: 0.5
    ramp_fraction: 0.5
  warmup_frames: 0
  rollout_frames: null
  save_dataset: false
  dataset_path: null
distributed:
  name: none
