# HopperBulletEnv-v0: one of the paper's locomotion tasks (Figs. 4 and 8). Episode cap 1000, the paper's
# (section 5: "1000 for other environments") and the id's own; budget 1M frames, the paper's.
name: hopper             # short name used in run directories and plots
id: HopperBulletEnv-v0   # Gymnasium id (any id with Box observations and actions works: env.id=...)
max_episode_steps: 1000  # episode cap for training and evaluation (the paper's: 1000); null keeps the id's own
paper_frames: 1000000    # the paper's training budget (section 5: 1M steps)
