# Walker2DBulletEnv-v0: paper episode cap 1000 (the id's own cap is kept when max_episode_steps is null).
name: walker2d                    # short name used in run directories and plots
id: Walker2DBulletEnv-v0                      # Gymnasium id (any id with Box observations and actions works: env.id=...)
max_episode_steps: 1000       # episode cap for training and evaluation (paper: 150 Reacher, 1000 others)
paper_frames: 1000000  # the paper's training budget on this env (experiments scale it by frames_scale)
