# qtopt-torchrl: one training run. The defaults list is the table of contents: one group per
# ablation axis of the paper. `python run.py` trains QT-Opt with the tuned schedule (recipe=tuned) on
# ReacherBulletEnv-v0 for 300k frames with seed 133156; `variant=vanilla` is the paper's vanilla QT-Opt.
# Override anything on the command line: `python run.py env=hopper loss=mse`.
defaults:
  - _self_                  # this file's keys first, so groups and experiments can override them
  - env: reacher            # task: reacher, halfcheetah, ant, hopper, walker2d, inverted_pendulum, pendulum
  - agent: qtopt            # critic head: qtopt (scalar MLP), q2r_opt (QR quantiles), q2f_opt (IQN)
  - loss: huber             # element loss of the TD error: huber, mse, pal
  - replay: uniform         # data-buffer sampling: uniform, per
  - exploration: epsilon    # exploration around the CEM policy: epsilon (-greedy), noisy (nets), gaussian (action noise)
  - recipe: tuned           # the update schedule (gamma, lr, tau, updates per rollout, warmup): tuned (= tuned_v1), tuned_v1, lean, lean_proposal, paper
  - data: online            # where transitions come from: online (collection from scratch), mixed, offline
  - variant: tuned          # a combination of the above under one curve name (experiments sweep it); the paper's
                            # variants (vanilla, pal, per, noisy, ...) and figures pin recipe=paper
  - distributed: none       # placement: none (one process), ray (Ray actors; pip install -e ".[distributed]")
  - optional experiment: null  # a paper figure: conf/experiment/*.yaml (run with -m)
  - optional tune: null     # a tuning study: conf/tune/*.yaml (run with -m; Hydra's Optuna sweeper, pip install -e ".[tune]")

experiment_name: null       # the paper figure a run belongs to (set by conf/experiment/*.yaml)
variant_name: tuned         # the curve a run draws in its figure (set by conf/variant/*.yaml)
frames_scale: 1.0           # experiments (-m experiment=...) train for frames_scale x the paper's budget, plots say so when < 1; one run: set total_frames
seed: 133156                # seeds Python, NumPy, torch and the envs (paper: 133156, 254306, 369070)
total_frames: 300000        # environment frames to train for, the x-axis everywhere (paper: 300k Reacher, 1M others)
batch_size: 256             # Bellman-update batch = gradient batch (paper: both equal the training-buffer size)
# gamma: the discount of the Bellman target, set by the recipe (conf/recipe/*.yaml: tuned 0.98, paper 0.9)
device: auto                # auto (CUDA when present, else CPU), cpu, cuda, cuda:N
resume: false               # continue from the last checkpoint in this run dir (pass hydra.run.dir=<run dir>); only total_frames, threads, logging, checkpoint and distributed keys may differ from the run's
threads: null               # torch intra-op threads (null: torch's default, all cores)

cem:                        # the CEM maximiser of Q over actions (QT-Opt: 64 / 6 / 2)
  num_samples: 64           # candidate actions per state and iteration
  num_elites: 6             # best candidates the Gaussian is refit to
  num_iterations: 2         # sample-score-refit rounds
  init_std: 1.0             # initial std in action-box units (1 = half the box width; mean starts at the centre)
  std_floor: 0.01           # lower bound of the refit std in box units (no collapse, no NaN with one elite)
  refit: clipped            # what the Gaussian is refit to: clipped (the elites' actions, QT-Opt) or raw (their draws before the clip: its mean may leave the box, so the search reaches the box's faces and corners)
  output: best              # what the search returns: best (the best candidate of any round, QT-Opt) or mean (the last round's elites' mean, clipped to the box)
  start: centre             # where acting's first Gaussian is centred: centre (the box's, QT-Opt) or proposal (each state's action of the target search's learned proposal, itself a first-round candidate; needs search.kind=proposal)

search:                     # the Bellman target's max over actions (acting always runs the CEM above)
  kind: cem                 # cem: a fresh CEM (cem.*) for every target; memory: around the best action remembered for each transition from its last target, plus uniform draws; proposal: memory's candidates plus a learned proposal mu(s') and draws around it, the proposal then regressed onto the best (Amortized Q-learning; qtopt_torchrl/modules/search.py)
  local_samples: 8          # memory: candidates drawn around the remembered action (proposal: around the proposal's action)
  local_std: 0.1            # memory, proposal: their std in half-widths of the box
  uniform_samples: 4        # memory, proposal: candidates drawn uniformly over the box (one starts the search where nothing is remembered)
  start: uniform            # memory, proposal: where a transition's search starts before anything is remembered: uniform (a draw) or action (the transition's own action, inside the data's support)
  proposal_hidden: [256, 256]  # proposal: hidden layer sizes of the proposal MLP (ReLU; observation -> tanh -> action box)
  proposal_lr: 1.0e-3       # proposal: Adam learning rate of the proposal's one step toward the search's best actions after each target

collector:                  # acting: the CEM policy over a batch of envs stepped together (or over one env)
  num_envs: 8               # envs stepped together, one CEM call per step for all (updates follow each ended episode)
  kind: vector              # batch for num_envs > 1: vector (Gymnasium SyncVectorEnv; fastest), serial, parallel

precision:
  cem: auto                 # dtype CEM scores candidates in: auto (bf16 on AMX/AVX512-BF16 CPUs and CUDA), fp32, bf16
  fused: true               # AMX CPUs: the CEM's bf16 scoring and the quantile Huber loss in the project's fused kernels (built with the system C compiler at first use, ~1 s, cached); false: oneDNN's calls and torch's formula
  compile: false            # torch.compile the targets' CEM (bf16 CPU path) or the generic scorer's element-wise stages (a C++ compiler, ~6 s)

target:                     # QT-Opt's lagged targets: theta1 = Polyak(theta), theta2 = lagged copy of theta1
  # tau: Polyak step of theta1, set by the recipe (tuned 0.02, paper 0.005; QT-Opt: 1e-4 over millions of steps)
  lag: 100                  # gradient steps between refreshes of theta2 from theta1 (QT-Opt: ~6000)

optim:
  # lr: Adam learning rate of the critic, set by the recipe (tuned 7.3e-4, paper 3e-4)
  lr_final: null            # anneal the learning rate linearly in frames from lr to this at total_frames (null: constant lr)
  max_grad_norm: 10.0       # gradient-norm clip (null: no clipping)

training:
  gpb: 1                    # gradient steps per Bellman update (paper: 1)
  buffer_size: null         # training-buffer size (null: batch_size, the paper's choice)
  # updates_per_rollout: gradient steps per ended rollout of each env, set by the recipe (tuned 150 per 150 frames,
  # paper 32 per episode; data.rollout_frames says which)

eval:                       # the paper's protocol: every 2048 frames, 10 deterministic episodes
  interval_frames: 2048     # frames between evaluations
  episodes: 10              # episodes per evaluation (stepped together, one CEM call per step)
  final_episodes: 100       # deterministic episodes of the final evaluation -> final_eval.json (0: none)
  objective: final          # what a sweep job returns to its sweeper (Optuna's): final (the final evaluation's mean, or
                            # the last curve evaluation's) or auc (the mean of the whole evaluation curve: less noisy)

checkpoint:
  interval_frames: 50000    # frames between checkpoints (one is also written at the end)
  interval_minutes: 5       # also checkpoint when this much wall time passed since the last one (null: frames only)

stabilizers:                # candidates against the critic's failure to rank actions (docs/learning.md); all off here (vanilla QT-Opt), recipe=tuned sets target_noise 0.2
  target_noise: 0.0         # TD3 target smoothing: std of the Gaussian added to the target's a*, in half-widths of the box (TD3: 0.2)
  target_noise_clip: 0.5    # that noise is clipped to +-this many half-widths (TD3: 0.5)
  twin: false               # an independent twin critic; the target's minimum over both critics' Polyak targets replaces the lagged copy
  n_step: 1                 # n-step returns (gamma^m bootstrap, m = steps until the episode or rollout ends, at most n)
  layer_norm: false         # LayerNorm before each hidden ReLU of the critic (off the fused fast path)

diagnose:                   # the critic diagnostic during training (python -m qtopt_torchrl.diagnose RUN does it on a checkpoint)
  interval_frames: null     # frames between probes -> <run dir>/diagnose.csv and TensorBoard diagnose/* (null: none; PyBullet envs)
  states: 10                # states per probe, from the greedy policy's own episodes
  actions: 5                # actions per state: the greedy one and uniform ones, each rolled out with the greedy policy
  episodes: 2               # greedy episodes the states come from
  tolerance: 0.001          # discounted weight each rollout leaves out (horizon log(tolerance) / log(gamma) steps)

logging:
  backend: tensorboard      # where the scalars go: tensorboard (<run dir>/tensorboard), csv (<run dir>/csv), mlflow (<run dir>/mlflow.db; extra [mlflow]), wandb (project below; extra [wandb]; WANDB_MODE=offline keeps it local), none
  project: qtopt-torchrl    # the W&B project of logging.backend=wandb
  tensorboard: true         # false: no scalars logged at all (older commands' switch; logging.backend=none says the same)
  progress: true            # progress bar (frames, eval return, updates/s, ETA) on stderr

hydra:
  help:                     # `python run.py --help`: the groups, then this file with its comments
    app_name: run.py
    template: |-
      python run.py [group=option ...] [key=value ...]   one training run (outputs/<env>-<agent>[-<choices>]/seed<seed>-<time>)
      python run.py -m experiment=<figure> [frames_scale=0.1] hydra/launcher=joblib threads=1   a paper figure's sweep (multirun/)

      == Config groups (group=option; each option's keys are commented in conf/<group>/<option>.yaml) ==
      $APP_CONFIG_GROUPS

      == conf/config.yaml (override any key: key=value; `--cfg job` prints the composed config) ==
      ${config_help:}

      Use --hydra-help for Hydra's own options.
  callbacks:
    startup_check:          # checks every value and the run dir before Hydra creates or writes anything there
      _target_: qtopt_torchrl.cli.StartupCheck
    sweep_report:           # lists the failed jobs of a multirun at its end (a failed job does not stop it)
      _target_: qtopt_torchrl.sweeps.SweepReport
  run:
    # outputs/<env>-<agent>[-<variant and non-default choices>]/seed<seed>-<time>, e.g. reacher-qtopt-per-mixed
    dir: outputs/${run_name:${env.name},${agent.name},${variant_name},${replay.name},${oc.select:replay.prioritize,null},${exploration.name},${loss.name},${data.mode},${oc.select:distributed.name,none}}/seed${seed}-${now:%Y%m%d-%H%M%S}
  sweep:                    # stable: a figure's jobs in multirun/<experiment_name>/<the job's overrides>, so the same
                            # command run again skips finished jobs and resumes stopped ones (qtopt_torchrl/sweeps.py)
    dir: multirun/${sweep_name:${experiment_name},${now:%Y%m%d-%H%M%S}}
    subdir: ${job_dir:${hydra.job.override_dirname},${hydra.sweeper.params}}
  job:
    chdir: false
    config:
      override_dirname:     # what names a job's directory: its overrides but these (they do not change its result)
        exclude_keys: [experiment, threads, resume, logging.progress, logging.tensorboard]
  job_logging:
    handlers:
      console:
        level: WARNING      # the terminal shows the progress bar, warnings and the end-of-run summary; <run dir>/run.log gets every line
