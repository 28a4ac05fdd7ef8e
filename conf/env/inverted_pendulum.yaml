# InvertedPendulumBulletEnv-v0: not one of the paper's tasks; a quick check that an agent learns (it survives
# or falls within seconds). Episode cap 1000, the id's own; budget 100k frames, this project's choice.
# Its survival reward wants gamma=0.99 (README, "Deviations and choices").
name: inverted_pendulum           # short name used in run directories and plots
id: InvertedPendulumBulletEnv-v0  # Gymnasium id (any id with Box observations and actions works: env.id=...)
max_episode_steps: 1000           # episode cap for training and evaluation: the id's own (null keeps it too)
paper_frames: 100000              # this project's budget (the paper has no runs here); experiments scale it by frames_scale
