"""Builders for the buffers of the paper's Fig. 1.

- The *data buffer* holds transitions from the collector (or an offline dataset): a TorchRL
  ``TensorDictReplayBuffer`` over a ``LazyTensorStorage``, sampled uniformly, or TorchRL's
  ``TensorDictPrioritizedReplayBuffer`` (sum tree) with ``replay=per``.
- The *training buffer* holds Bellman-updated transitions (transition + ``target_value`` + the
  ``data_source`` / ``data_index`` each came from, so priorities can be routed back). Its size equals
  the Bellman batch by default (the paper's choice) and it is sampled without replacement, so with
  one gradient step per Bellman update (gpb = 1) every Bellman-updated transition is trained on once.
  Prioritized (``replay.prioritize=training|both``), it is TorchRL's prioritized buffer too, and a FIFO
  of several Bellman batches (``training_buffer_size``): a buffer of one batch, overwritten by every
  Bellman update at the max priority, would sample uniformly whatever priorities came back.

Importance weights. A prioritized buffer's sample carries TorchRL's ``priority_weight``,
``(N P(i))^-beta`` divided by the buffer's largest possible weight, and ``max_weight``, that largest
weight, so that samples of two buffers can be put on one scale (``data.mixing.MixedReplay``). Where
both the data and the training buffer are prioritized, the data sampling's weight travels with the
transition as ``data_priority_weight`` and the loss applies the product of both (``combine_weights``).

Priorities (``td_error``, written by the loss) go back to the buffer(s) that were prioritized:
``route_priorities`` sends each sample's priority to the data buffer named by its ``data_source``,
at its ``data_index``, and the training buffer's own priorities to the training buffer.

Keys. The loop's four keys (the priority, the importance weight, ``data_source``, ``data_index``) are the
loss's: every function here takes ``keys``, a loss's ``tensor_keys`` (``QTOptLoss._AcceptedKeys``), so
``loss.set_keys(priority=...)`` holds end to end; ``None`` means the loss's defaults. TorchRL's samplers
write their weight under ``priority_weight`` and the sampled positions under ``index``: those two names are
TorchRL's, renamed to the loss's keys as soon as a sample leaves a buffer.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import (
    LazyTensorStorage,
    RandomSampler,
    ReplayBuffer,
    SamplerWithoutReplacement,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
)

SAMPLER_WEIGHT_KEY = "priority_weight"  # where TorchRL's prioritized sampler writes its importance weights
DATA_WEIGHT_KEY = "data_priority_weight"  # the data sampling's weight, kept in a prioritized training buffer
MAX_WEIGHT_KEY = "max_weight"  # the largest importance weight of the buffer a sample came from


def loss_keys(keys=None):
    """The PER loop's keys: ``keys`` (a loss's ``tensor_keys``), else the loss's defaults."""
    if keys is not None:
        return keys
    from qtopt_torchrl.objectives.qtopt import QTOptLoss

    return QTOptLoss.default_keys()


def rename(batch: TensorDictBase, old, new) -> TensorDictBase:
    """Move ``batch[old]`` to ``batch[new]`` (nothing when ``old`` is absent or the names are equal)."""
    if old != new and old in batch.keys(include_nested=True):
        batch.set(new, batch.pop(old))
    return batch


@dataclass(frozen=True)
class PERConfig:
    """Prioritized replay (Schaul et al. 2016) as the paper sets it.

    Args:
        alpha: prioritisation exponent, ``P(i) = p_i**alpha / sum_k p_k**alpha`` (paper: 0.5).
        beta_start, beta_end: importance-sampling exponent, annealed linearly over training (0.4 -> 1).
        eps: added to every priority so that none is zero.
    """

    alpha: float = 0.5
    beta_start: float = 0.4
    beta_end: float = 1.0
    eps: float = 1e-6

    def beta(self, progress: float) -> float:
        """Beta after ``progress`` (0 to 1) of training."""
        return self.beta_start + (self.beta_end - self.beta_start) * min(max(progress, 0.0), 1.0)

# What a stored transition keeps: the loss reads no more than this.
TRANSITION_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "done"),
)


def select_transitions(batch: TensorDictBase) -> TensorDictBase:
    """Flat ``[N]`` transitions with only ``TRANSITION_KEYS`` (drops collector and logging keys)."""
    return batch.select(*TRANSITION_KEYS).reshape(-1)


class PrioritizedReplay(TensorDictPrioritizedReplayBuffer):
    """TorchRL's sum-tree buffer whose samples also carry ``max_weight``, the normaliser of their weights.

    TorchRL divides ``w_i = (N P(i))^-beta`` by the buffer's largest weight, ``(N p_min / p_sum)^-beta``,
    so the weights of two buffers are on unrelated scales; ``max_weight`` undoes that where needed.
    """

    def sample(self, *args, **kwargs):
        batch = super().sample(*args, **kwargs)
        n = len(self.storage)
        sampler = self.sampler
        # (the sampler's trees hold p ** alpha; TorchRL exposes no public query of their sum and min)
        p_sum, p_min = float(sampler._sum_tree.query(0, n)), float(sampler._min_tree.query(0, n))
        max_weight = (n * p_min / p_sum) ** (-sampler.beta)
        batch.set(MAX_WEIGHT_KEY, torch.full(batch.shape, max_weight, dtype=torch.float32, device=batch.device))
        return batch


def combine_weights(batch: TensorDictBase, keys=None) -> TensorDictBase:
    """The loss's importance weight of a training batch: the training buffer's times the data buffer's.

    With both buffers prioritized (``replay.prioritize=both``) each sample went through two non-uniform
    samplings, so its gradient carries both corrections, ``w = w_training * w_data``; with one of them
    prioritized, its weight alone. It lands under the loss's weight key (``keys``: a loss's ``tensor_keys``).
    """
    key = loss_keys(keys).priority_weight
    batch.pop(MAX_WEIGHT_KEY, None)
    rename(batch, SAMPLER_WEIGHT_KEY, key)  # (the training buffer's own sampling)
    data_weight = batch.pop(DATA_WEIGHT_KEY, None)
    if data_weight is not None:
        weight = batch.get(key, None)
        batch.set(key, data_weight if weight is None else weight * data_weight.reshape(weight.shape))
    return batch


class _SaveFilled:
    """Save hook of a storage: only its filled rows go to disk (a 500k-transition storage holding 2,400
    would otherwise write 47 MB of zeros at every checkpoint)."""

    def __init__(self, storage: LazyTensorStorage):
        self.storage = storage

    def __call__(self, data, path=None):
        return data[: len(self.storage)]


class _LoadFilled:
    """Load hook matching ``_SaveFilled``: the saved rows back at the front of a full-capacity storage."""

    def __init__(self, storage: LazyTensorStorage):
        self.storage = storage

    def __call__(self, data, out=None):
        capacity = self.storage.max_size
        if data.shape[0] == capacity:  # (a full buffer, or a checkpoint from before filled-only saves)
            return data
        if out is None:  # an empty storage: TorchRL allocates it from the row shapes of what we return
            out = data[0].expand(capacity).clone().zero_()
        out[: data.shape[0]] = data
        return out


def keep_filled_rows(buffer: ReplayBuffer) -> ReplayBuffer:
    """Make ``buffer.dumps`` write only its storage's filled rows, and ``buffer.loads`` read them back
    (hooks go on the buffer, after it has set up its storage's checkpointer)."""
    storage = buffer.storage
    buffer.register_save_hook(_SaveFilled(storage))
    buffer.register_load_hook(_LoadFilled(storage))
    return buffer


class UniformReplay(TensorDictReplayBuffer):
    """TorchRL's uniform buffer, with a batch as plain tensors (``sample_columns``) for the update on plain tensors
    (``fast.update.PlainUpdate``)."""

    _columns = None  # (the storage's TensorDict, the keys, their columns)

    def sample_columns(self, keys: tuple, batch_size: int | None = None, with_index: bool = False) -> list[torch.Tensor]:
        """The columns ``keys`` of a batch of ``batch_size`` (default: the buffer's) its sampler draws, the draws
        ``sample`` makes, gathered from the storage's tensors by ``index_select``: what ``sample`` returns without
        its TensorDict of every key, its transforms and bookkeeping (0.02 against 0.14 ms for a Reacher batch).
        With ``with_index``, the sampled slots ``[B]`` (``sample``'s ``index``, the batch's ``data_index``) come
        last. Needs a ``LazyTensorStorage`` and no transforms."""
        index, _ = self.sampler.sample(self.storage, batch_size or self.batch_size)
        storage = self.storage._storage  # (made at the first write; a checkpoint's load writes into it)
        if self._columns is None or self._columns[0] is not storage or self._columns[1] != keys:
            self._columns = (storage, keys, [storage.get(key) for key in keys])
        columns = [column.index_select(0, index) for column in self._columns[2]]
        return [*columns, torch.as_tensor(index)] if with_index else columns


def _make_buffer(size: int, batch_size: int, device, per: PERConfig | None, sampler) -> TensorDictReplayBuffer:
    """A TorchRL buffer over a ``LazyTensorStorage``: prioritized with ``per``, else with ``sampler``."""
    storage = LazyTensorStorage(size, device=device)
    if per is None:
        return keep_filled_rows(UniformReplay(storage=storage, sampler=sampler, batch_size=batch_size))
    # New transitions enter at the running max priority (TorchRL's default), as in Schaul et al.; priorities
    # come back by index (route_priorities), so the buffer's own priority_key is never read.
    return keep_filled_rows(PrioritizedReplay(
        alpha=per.alpha, beta=per.beta_start, eps=per.eps, storage=storage, batch_size=batch_size,
    ))


def is_prioritized(buffer: ReplayBuffer) -> bool:
    return isinstance(buffer, TensorDictPrioritizedReplayBuffer)


def make_data_buffer(
    capacity: int, batch_size: int, device: str = "cpu", per: PERConfig | None = None
) -> TensorDictReplayBuffer:
    """Data buffer of ``capacity`` transitions (FIFO once full): uniform, or prioritized with ``per``.

    Args:
        capacity: transitions kept (paper: 500k).
        batch_size: Bellman-update batch sampled from it.
        device: where the storage lives.
        per: prioritized-replay settings; ``None`` for uniform sampling.
    """
    if capacity < 1 or batch_size < 1:
        raise ValueError(f"replay.capacity and batch_size must be >= 1, got {capacity}, {batch_size}")
    return _make_buffer(capacity, batch_size, device, per, RandomSampler())


def make_training_buffer(
    size: int, batch_size: int, device: str = "cpu", per: PERConfig | None = None
) -> TensorDictReplayBuffer:
    """Training buffer of ``size`` Bellman-updated transitions (FIFO): sampled without replacement, or
    prioritized with ``per`` (its weights, times the data buffer's where that is prioritized too, are the
    ones the loss applies).

    Args:
        size: transitions it holds (paper: equal to the Bellman batch; larger when prioritized, see
            ``training_buffer_size``).
        batch_size: gradient batch.
        device: where the storage lives.
        per: prioritized-replay settings; ``None`` for sampling without replacement.
    """
    if size < batch_size:
        raise ValueError(f"training_buffer.size ({size}) must be >= batch_size ({batch_size})")
    return _make_buffer(size, batch_size, device, per, SamplerWithoutReplacement())


def training_buffer_size(batch_size: int, size: int | None, prioritized: bool, batches: int) -> int:
    """Transitions the training buffer keeps: ``size`` if given; else one Bellman batch (the paper's
    uniform training buffer) or, prioritized, a FIFO of ``batches`` Bellman batches, so that a
    transition stays ``batches`` gradient steps and its priority decides how often it is trained on
    (``batches`` x ``batch_size`` draws over its stay: once on average at gpb = 1)."""
    if size is not None:
        return size
    return batch_size * (batches if prioritized else 1)


def set_beta(buffers: list[ReplayBuffer | None], beta: float) -> None:
    """Set beta of every prioritized buffer among ``buffers`` (annealed by ``schedule.Schedule.beta``).

    TorchRL's ``LinearScheduler`` counts its own ``step()`` calls; training here is measured in
    frames and rollouts vary in length, so beta is set from the frame count instead.
    """
    for buffer in buffers:
        if buffer is not None and is_prioritized(buffer):
            buffer.sampler.beta = beta


def route_priorities(
    batch: TensorDictBase, data_buffers: list[ReplayBuffer | None], training_buffer: ReplayBuffer, keys=None
) -> None:
    """Send the loss's priorities back to every prioritized buffer the samples of ``batch`` came from.

    Args:
        batch: a training batch after the loss: ``td_error``, ``data_source``, ``data_index`` (and the
            training buffer's own ``index``).
        data_buffers: the data buffers, indexed by ``data_source`` (``None`` for an absent one).
        training_buffer: the training buffer the batch was sampled from.
        keys: the loss's ``tensor_keys`` (its names of those three keys); ``None``: the defaults.
    """
    keys = loss_keys(keys)
    priority = batch.get(keys.priority).reshape(-1)
    if is_prioritized(training_buffer):
        training_buffer.update_priority(batch.get("index"), priority)
    source = batch.get(keys.data_source).reshape(-1)
    index = batch.get(keys.data_index).reshape(-1)
    for source_id, buffer in enumerate(data_buffers):
        if buffer is not None and is_prioritized(buffer):
            mask = source == source_id
            if mask.any():
                buffer.update_priority(index[mask], priority[mask])
