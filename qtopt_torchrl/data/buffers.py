"""Builders for the buffers of the paper's Fig. 1.

- The *data buffer* holds transitions from the collector (or an offline dataset): a TorchRL
  ``TensorDictReplayBuffer`` over a ``LazyTensorStorage``, sampled uniformly, or TorchRL's
  ``TensorDictPrioritizedReplayBuffer`` (sum tree) with ``replay=per``.
- The *training buffer* holds Bellman-updated transitions (transition + ``target_value`` + the
  ``data_source`` / ``data_index`` each came from, so priorities can be routed back). Its size equals
  the Bellman batch by default (the paper's choice) and it is sampled without replacement, so with
  one gradient step per Bellman update (gpb = 1) every Bellman-updated transition is trained on once.
  Prioritized (``replay.prioritize=training|both``), it is TorchRL's prioritized buffer too.

Priorities (``td_error``, written by the loss) go back to the buffer(s) that were prioritized:
``route_priorities`` sends each sample's priority to the data buffer named by its ``data_source``,
at its ``data_index``, and the training buffer's own priorities to the training buffer.
"""
from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDictBase
from torchrl.data import (
    LazyTensorStorage,
    RandomSampler,
    ReplayBuffer,
    SamplerWithoutReplacement,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
)

PRIORITY_KEY = "td_error"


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


def _make_buffer(size: int, batch_size: int, device, per: PERConfig | None, sampler) -> TensorDictReplayBuffer:
    """A TorchRL buffer over a ``LazyTensorStorage``: prioritized with ``per``, else with ``sampler``."""
    storage = LazyTensorStorage(size, device=device)
    if per is None:
        return TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size)
    # New transitions enter at the running max priority (TorchRL's default), as in Schaul et al.
    return TensorDictPrioritizedReplayBuffer(
        alpha=per.alpha, beta=per.beta_start, eps=per.eps, storage=storage, batch_size=batch_size,
        priority_key=PRIORITY_KEY,
    )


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
    """Training buffer of ``size`` Bellman-updated transitions: sampled without replacement, or
    prioritized with ``per`` (then its own importance weights are the ones the loss applies).

    Args:
        size: transitions it holds (paper: equal to the Bellman batch).
        batch_size: gradient batch.
        device: where the storage lives.
        per: prioritized-replay settings; ``None`` for sampling without replacement.
    """
    if size < batch_size:
        raise ValueError(f"training_buffer.size ({size}) must be >= batch_size ({batch_size})")
    return _make_buffer(size, batch_size, device, per, SamplerWithoutReplacement())


def set_beta(buffers: list[ReplayBuffer], per: PERConfig | None, progress: float) -> None:
    """Anneal beta of every prioritized buffer to its value at ``progress`` (0 to 1) of training.

    TorchRL's ``LinearScheduler`` counts its own ``step()`` calls; training here is measured in
    frames and rollouts vary in length, so beta is set from the frame count instead.
    """
    if per is None:
        return
    for buffer in buffers:
        if is_prioritized(buffer):
            buffer.sampler.beta = per.beta(progress)


def route_priorities(
    batch: TensorDictBase, data_buffers: list[ReplayBuffer | None], training_buffer: ReplayBuffer
) -> None:
    """Send the loss's priorities back to every prioritized buffer the samples of ``batch`` came from.

    Args:
        batch: a training batch after the loss: ``td_error``, ``data_source``, ``data_index`` (and the
            training buffer's own ``index``).
        data_buffers: the data buffers, indexed by ``data_source`` (``None`` for an absent one).
        training_buffer: the training buffer the batch was sampled from.
    """
    priority = batch.get(PRIORITY_KEY).reshape(-1)
    if is_prioritized(training_buffer):
        training_buffer.update_priority(batch.get("index"), priority)
    source = batch.get("data_source").reshape(-1)
    index = batch.get("data_index").reshape(-1)
    for source_id, buffer in enumerate(data_buffers):
        if buffer is not None and is_prioritized(buffer):
            mask = source == source_id
            if mask.any():
                buffer.update_priority(index[mask], priority[mask])
