# Gaussian action noise around the CEM policy (TD3's exploration; TorchRL's AdditiveGaussianModule): the CEM's
# action plus N(0, sigma) in half-widths of the action box, clipped to the box. Evaluation is the CEM alone.
name: gaussian              # exploration: gaussian
sigma: 0.1                  # noise std in half-widths of the action box (TD3: 0.1)
