"""Builders for the buffers of the paper's Fig. 1.

- The *data buffer* holds transitions from the collector (or an offline dataset): a TorchRL
  ``TensorDictReplayBuffer`` over a ``LazyTensorStorage``, sampled uniformly.
- The *training buffer* holds Bellman-updated transitions (transition + ``target_value`` + the
  ``data_source`` / ``data_index`` each came from, so priorities can be routed back). Its size equals
  the Bellman batch by default (the paper's choice) and it is sampled without replacement, so with
  one gradient step per Bellman update (gpb = 1) every Bellman-updated transition is trained on once.
"""
from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.data import (
    LazyTensorStorage,
    RandomSampler,
    SamplerWithoutReplacement,
    TensorDictReplayBuffer,
)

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


def make_data_buffer(capacity: int, batch_size: int, device: str = "cpu") -> TensorDictReplayBuffer:
    """Uniform data buffer of ``capacity`` transitions (FIFO once full).

    Args:
        capacity: transitions kept (paper: 500k).
        batch_size: Bellman-update batch sampled from it.
        device: where the storage lives.
    """
    if capacity < 1 or batch_size < 1:
        raise ValueError(f"replay.capacity and batch_size must be >= 1, got {capacity}, {batch_size}")
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity, device=device),
        sampler=RandomSampler(),
        batch_size=batch_size,
    )


def make_training_buffer(size: int, batch_size: int, device: str = "cpu") -> TensorDictReplayBuffer:
    """Training buffer of ``size`` Bellman-updated transitions, sampled without replacement.

    Args:
        size: transitions it holds (paper: equal to the Bellman batch).
        batch_size: gradient batch.
        device: where the storage lives.
    """
    if size < batch_size:
        raise ValueError(f"training_buffer.size ({size}) must be >= batch_size ({batch_size})")
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(size, device=device),
        sampler=SamplerWithoutReplacement(),
        batch_size=batch_size,
    )
