# Noisy nets (Fortunato et al. 2017): the critic's last layer is TorchRL's factorised NoisyLinear,
# its noise resampled after every gradient step; no epsilon. Evaluation uses the mean weights.
name: noisy                 # exploration: noisy
sigma_init: 0.01            # Fortunato's sigma_0: weights' and bias's noise std start at sigma_0/sqrt(in) (paper: 0.01 on-policy, 0.05 mixed)
epsilon: 0.0                # epsilon-greedy is off with noisy nets (the paper)
