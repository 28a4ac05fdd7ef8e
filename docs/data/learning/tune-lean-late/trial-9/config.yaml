experiment_name: tune_lean
variant_name: lean
frames_scale: 1.0
seed: 133156
total_frames: 60000
batch_size: 256
device: auto
resume: false
threads: 1
cem:
  num_samples: 64
  num_elites: 8
  num_iterations: 4
  init_std: 0.05
  std_floor: 0.01
  refit: raw
  output: best
  start: proposal
search:
  kind: proposal
  local_samples: 11
  local_std: 0.3138059469067623
  uniform_samples: 8
  start: uniform
  proposal_hidden:
  - 128
  - 128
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
  tau: 0.02
optim:
  lr_final: null
  max_grad_norm: 10.0
  lr: 0.0010165558775187275
training:
  gpb: 1
  buffer_size: null
  updates_per_rollout: 150
eval:
  interval_frames: 2048
  episodes: 10
  final_episodes: 0
  objective: auc
checkpoint:
  interval_frames: 50000
  interval_minutes: 5
stabilizers:
  target_noise: 0.2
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
  name: qtopt_late_action
  critic: late_action
  hidden_sizes:
  - 256
  - 256
  action_layer: 1
loss:
  name: huber
  kappa: 1.0
replay:
  name: uniform
  capacity: 500000
exploration:
  name: epsilon
  epsilon: 0.02
gamma: 0.98
data:
  warmup_frames: 10000
  rollout_frames: 150
  mode: online
  save_dataset: false
  dataset_path: null
  offline_path: null
distributed:
  name: none
