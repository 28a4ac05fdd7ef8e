# Pendulum-v1 (Gymnasium classic control): not one of the paper's tasks; the smallest env with a Box action, for
# smoke tests without PyBullet. Episode cap 200, the id's own; budget 100k frames, this project's choice.
name: pendulum          # short name used in run directories and plots
id: Pendulum-v1         # Gymnasium id (any id with Box observations and actions works: env.id=...)
max_episode_steps: 200  # episode cap for training and evaluation: the id's own (null keeps it too)
paper_frames: 100000    # this project's budget (the paper has no runs here); experiments scale it by frames_scale
