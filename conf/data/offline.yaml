# QT-Opt's pure offline mode: train from the offline dataset alone; the env is used for evaluation only.
# Each round of training.updates_per_rollout updates counts one rollout's worth of frames (rollout_frames,
# or one episode cap), so offline curves share the x-axis and update budget of online runs.
mode: offline               # data mode: online, mixed, offline
offline_path: ???           # dataset directory (from data.save_dataset=true or `datasets from-checkpoint`)
warmup_frames: 0            # unused offline (nothing is collected)
# rollout_frames: set by the recipe (conf/recipe/*.yaml: tuned 150, paper null): frames per rollout of each env
# (null: one complete episode per rollout, as the paper; offline: the frames a round of updates counts, null: the episode cap)
save_dataset: false         # unused offline (there is no online buffer)
dataset_path: null          # unused offline
