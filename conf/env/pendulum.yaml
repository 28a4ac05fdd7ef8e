# Pendulum-v1: paper episode cap 200 (the id's own cap is kept when max_episode_steps is null).
name: pendulum                    # short name used in run directories and plots
id: Pendulum-v1                      # Gymnasium id (any id with Box observations and actions works: env.id=...)
max_episode_steps: 200       # episode cap for training and evaluation (paper: 150 Reacher, 1000 others)
paper_frames: 100000  # the paper's training budget on this env (experiments scale it by frames_scale)
