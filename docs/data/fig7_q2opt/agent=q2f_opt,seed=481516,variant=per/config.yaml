experiment_name: fig7_q2opt
variant_name: per
frames_scale: 1.0
seed: 481516
total_frames: 300000
batch_size: 256
device: auto
resume: true
threads: 1
cem:
  num_samples: 64
  num_elites: 6
  num_iterations: 2
  init_std: 1.0
  std_floor: 0.01
  refit: clipped
  output: best
  start: centre
search:
  kind: cem
  local_samples: 8
  local_std: 0.1
  uniform_samples: 4
  start: uniform
  proposal_hidden:
  - 256
  - 256
  proposal_lr: 0.001
collector:
  num_envs: 8
  kind: vector
precision:
  cem: auto
  fused: true
  compile: false
target:
  lag: 100
  tau: 0.005
optim:
  lr_final: null
  max_grad_norm: 10.0
  lr: 0.0003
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
  interval_minutes: 5
stabilizers:
  target_noise: 0.0
  target_noise_clip: 0.5
  twin: false
  n_step: 1
  layer_norm: false
diagnose:
  interval_frames: null
  states: 10
  actions: 5
  episodes: 2
  tolerance: 0.001
logging:
  backend: tensorboard
  project: qtopt-torchrl
  tensorboard: true
  progress: true
env:
  name: reacher
  id: ReacherBulletEnv-v0
  max_episode_steps: 150
  paper_frames: 300000
agent:
  name: q2f_opt
  critic: iqn
  hidden_sizes:
  - 256
  - 256
  embedding_layer: last
  num_cosines: 64
  num_taus: 32
  num_target_taus: 32
  num_scoring_taus: 32
  risk: neutral
  risk_eta: 0.0
loss:
  name: huber
  kappa: 1.0
replay:
  name: per
  capacity: 500000
  prioritize: data
  training_buffer_batches: 4
  alpha: 0.5
  beta_start: 0.4
  beta_end: 1.0
  eps: 1.0e-06
exploration:
  name: epsilon
  epsilon: 0.02
  sigma_init: 0.05
gamma: 0.9
data:
  warmup_frames: 0
  rollout_frames: null
  mode: mixed
  offline_path: datasets/reacher-online
  online_fraction:
    start: 0.0
    end: 0.5
    ramp_fraction: 0.5
  save_dataset: false
  dataset_path: null
distributed:
  name: none
