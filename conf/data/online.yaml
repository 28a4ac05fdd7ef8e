# The paper's on-policy training: start empty, collect with the current CEM policy.
mode: online                # data mode: online, mixed, offline
# warmup_frames: set by the recipe (conf/recipe/*.yaml: tuned 10000, paper 1500): random frames before the CEM
# policy acts and training starts (in whole rollouts)
# rollout_frames: set by the recipe (conf/recipe/*.yaml: tuned 150, paper null): frames per rollout of each env
# (null: one complete episode per rollout, as the paper; offline: the frames a round of updates counts, null: the episode cap)
save_dataset: false         # at the end, save the online data buffer as an offline dataset
dataset_path: null          # where (null: <run dir>/dataset); feed it to data=mixed data.offline_path=...
offline_path: null          # unused online (mixed and offline modes read their dataset from here)
