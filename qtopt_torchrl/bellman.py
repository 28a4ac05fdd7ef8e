"""The Bellman updater of the paper's Fig. 1.

It samples transitions from the data buffer(s), computes their targets with the CEM over the
lagged target critics (no gradient), and writes transition + ``target_value`` + where each came
from (``data_source``, ``data_index``) into the training buffer. It owns no parameters: the target
critics live in the loss module, so a Ray actor (distributed mode) only needs the loss's weights.

Importance weights: with only the data buffer prioritized, the weights of the data-buffer sampling
travel with the transition (``priority_weight``) to the loss (the paper, section 3.1). When the training
buffer is prioritized too, the paper drops the data weights ("only sampling non-uniformly"); here they
travel as ``data_priority_weight`` and the loss applies their product with the training buffer's own
(``data.buffers.combine_weights``), so the gradient carries the correction of both samplings.

The paper's training buffer is one Bellman batch large and sampled uniformly without replacement, so
each of its samples is the latest Bellman batch in a new order. ``holds_one_batch`` says when that is
so; the trainer then trains on the batch ``update(push=False)`` returns and skips the buffer's write and
read (0.6 ms of a 10 ms update at paper settings, ``benchmarks/profile_update.py``). The loss is a mean
over the batch, so only the order of a floating-point sum differs.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement

from qtopt_torchrl.data.buffers import DATA_WEIGHT_KEY, is_prioritized, loss_keys, rename
from qtopt_torchrl.data.mixing import MixedReplay
from qtopt_torchrl.objectives.qtopt import QTOptLoss


def keep_data_weights(batch: TensorDictBase, training_prioritized: bool, keys=None) -> TensorDictBase:
    """Where the training buffer is prioritized its sampling writes its own weights: keep the data
    buffer's (the loss's ``priority_weight`` key of ``keys``) under ``data_priority_weight`` for the
    product (``combine_weights``)."""
    if training_prioritized:
        rename(batch, loss_keys(keys).priority_weight, DATA_WEIGHT_KEY)
    return batch


class BellmanUpdater:
    """Fills the training buffer with Bellman-updated transitions.

    Args:
        loss: the loss module whose ``compute_target`` gives clipped double-Q targets.
        data: the data buffers (a ``MixedReplay``, or one buffer: online data only).
        training_buffer: where updated transitions go.
        batch_size: transitions per Bellman update.
    """

    def __init__(
        self,
        loss: QTOptLoss,
        data: MixedReplay | ReplayBuffer,
        training_buffer: ReplayBuffer,
        batch_size: int,
    ):
        self.loss = loss
        self.data = data if isinstance(data, MixedReplay) else MixedReplay(data, None)
        self.training_buffer = training_buffer
        self.batch_size = batch_size

    @property
    def data_buffers(self) -> list[ReplayBuffer | None]:
        """The data buffers indexed by ``data_source``, for priority routing."""
        return self.data.buffers

    def sample(self) -> TensorDictBase:
        """A Bellman batch from the data buffer(s), tagged with its source and index."""
        batch = self.data.sample(self.batch_size, self.loss.tensor_keys)
        return keep_data_weights(batch, is_prioritized(self.training_buffer), self.loss.tensor_keys)

    @property
    def holds_one_batch(self) -> bool:
        """Whether every sample of the training buffer is a reordering of the latest Bellman batch: a
        uniform buffer sampled without replacement, exactly one batch large (the paper's setting)."""
        buffer = self.training_buffer
        return (
            isinstance(getattr(buffer, "sampler", None), SamplerWithoutReplacement)
            and getattr(buffer.storage, "max_size", None) == self.batch_size
            and getattr(buffer, "batch_size", None) == self.batch_size
        )

    @torch.no_grad()
    def update(self, push: bool = True) -> TensorDictBase:
        """One Bellman update: sample, compute targets, push to the training buffer (unless ``push``
        is false: see ``holds_one_batch``). Returns the updated batch."""
        batch = self.sample()
        batch.set(self.loss.tensor_keys.target_value, self.loss.compute_target(batch))
        if push:
            self.training_buffer.extend(batch)
        return batch
