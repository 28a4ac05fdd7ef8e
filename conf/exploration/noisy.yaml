# Noisy nets (Fortunato et al. 2017): the critic's last layer is TorchRL's factorised NoisyLinear,
# its noise resampled after every gradient step; no epsilon. Evaluation uses the mean weights.
name: noisy                 # exploration: noisy
sigma_init: 0.01            # initial noise std of the noisy layer (paper: 0.01 on-policy, 0.05 mixed)
epsilon: 0.0                # epsilon-greedy is off with noisy nets (the paper)
