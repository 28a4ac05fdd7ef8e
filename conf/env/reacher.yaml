# ReacherBulletEnv-v0: the paper's main task (Figs. 2-7, and Fig. 4's PER runs). Its episode cap, 150 steps, is
# the paper's (section 5: "150 for Reacher") and the id's own; its budget, 300k frames, the paper's (section 5).
name: reacher            # short name used in run directories and plots
id: ReacherBulletEnv-v0  # Gymnasium id (any id with Box observations and actions works: env.id=...)
max_episode_steps: 150   # episode cap for training and evaluation (the paper's: 150); null keeps the id's own
paper_frames: 300000     # the paper's training budget on Reacher (section 5: 300k steps)
