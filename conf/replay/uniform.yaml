# Uniform sampling from the data buffer (TorchRL TensorDictReplayBuffer + RandomSampler).
name: uniform               # data-buffer sampler: uniform, per
capacity: 500000            # transitions kept in the data buffer (paper: 500k)
