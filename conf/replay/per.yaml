# Prioritized experience replay (Schaul et al. 2016) with TorchRL's sum-tree sampler, as the paper sets
# it (section 3.1): alpha 0.5, beta 0.4 -> 1 linearly over training, priority = element-wise loss.
name: per                   # data-buffer sampler: uniform, per
capacity: 500000            # transitions kept in the data buffer (paper: 500k)
prioritize: data            # which buffers are prioritized (the paper's three cases): data, training, both
training_buffer_batches: 4  # prioritized training buffer: a FIFO of this many Bellman batches when training.buffer_size
                            # is null (paper: one batch, which samples uniformly whatever its priorities; see README)
alpha: 0.5                  # prioritization exponent, P(i) = p_i^alpha / sum_k p_k^alpha (paper: 0.5)
beta_start: 0.4             # importance-sampling exponent at the start of training (paper: 0.4)
beta_end: 1.0               # ... annealed linearly to this by the end of training (paper: 1)
eps: 1.0e-6                 # added to every priority so that none is zero
