# The paper's mixed policy (section 4): an offline dataset plus online collection, one rollout per 32
# gradient steps; the online share of each batch grows linearly from 0% to 50% over the first 50% of
# training. Offline priorities start fresh (the paper saves none).
mode: mixed                 # data mode: online, mixed, offline
offline_path: ???           # dataset directory (from data.save_dataset=true or `datasets from-checkpoint`)
online_fraction:            # online share of every Bellman batch, exact per batch
  start: 0.0                # share at the start of training (paper: 0)
  end: 0.5                  # share at the end of the ramp and after it (paper: 0.5)
  ramp_fraction: 0.5        # fraction of training over which the share ramps linearly (paper: 0.5)
warmup_frames: 0            # random-action frames before the CEM policy acts (the offline data trains at once)
# rollout_frames: set by the recipe (conf/recipe/*.yaml: tuned 150, paper null): frames per rollout of each env
# (null: one complete episode per rollout, as the paper; offline: the frames a round of updates counts, null: the episode cap)
save_dataset: false         # at the end, save the online data buffer as an offline dataset
dataset_path: null          # where (null: <run dir>/dataset)
