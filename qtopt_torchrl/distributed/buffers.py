"""The data and training buffers as Ray actors: TorchRL's ``RayReplayBuffer`` over the same buffers.

Each buffer is one Ray actor created by TorchRL's ``RayReplayBuffer``, holding the very classes the
single-process path builds in ``qtopt_torchrl.data.buffers`` (``TensorDictReplayBuffer`` over a
``LazyTensorStorage``; TorchRL's sum-tree ``TensorDictPrioritizedReplayBuffer`` with ``replay=per``),
so a checkpoint's buffer folders (``ReplayBuffer.dumps``) read the same in both modes.

``RayReplayBuffer`` builds its actor as ``cls(*args, delayed_init=..., **kwargs)`` and expects the
storage as a constructor, so that nothing heavy is pickled. ``TensorDictPrioritizedReplayBuffer`` has
no ``delayed_init`` argument and wants a storage instance, so it does not work there as is.
``RayPrioritizedBuffer`` is the wrapper: a subclass that drops ``delayed_init``, builds the storage from
its constructor inside the actor, and adds ``set_beta`` (the single-process path sets
``buffer.sampler.beta``, an attribute a Ray client cannot reach).

Buffer actors are pinned to the driver's node: ``dumps``/``loads`` run inside the actor, so the
checkpoint folders land on the driver's disk, next to ``state.pt``. ``RayBuffers`` is how the distributed trainer
builds them: the run's replay is ``data.replay.make_replay``'s, as in a single process.
"""
from __future__ import annotations

from functools import partial

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
from torchrl.data import (
    LazyTensorStorage,
    RandomSampler,
    SamplerWithoutReplacement,
    TensorDictReplayBuffer,
)
from torchrl.data.replay_buffers.ray_buffer import RayReplayBuffer

from qtopt_torchrl.data.buffers import PERConfig, PrioritizedReplay, keep_filled_rows


class RayPrioritizedBuffer(PrioritizedReplay):
    """The prioritized buffer of the single-process path, constructible by ``RayReplayBuffer`` in a Ray actor.

    Args:
        storage: a storage or a zero-argument storage constructor (called inside the actor).
        delayed_init: accepted for ``RayReplayBuffer`` and ignored (the buffer is built at once).
        **kwargs: ``TensorDictPrioritizedReplayBuffer``'s arguments (``alpha``, ``beta``, ...).
    """

    def __init__(self, *, storage=None, delayed_init: bool = False, **kwargs):
        del delayed_init
        if callable(storage) and not hasattr(storage, "max_size"):
            storage = storage()
        super().__init__(storage=storage, **kwargs)
        keep_filled_rows(self)  # (checkpoint folders as the single-process buffers write them)

    def set_beta(self, beta: float) -> None:
        """The importance-sampling exponent (annealed by the trainer from the frame count)."""
        self.sampler.beta = beta


class RayUniformBuffer(TensorDictReplayBuffer):
    """TorchRL's buffer inside a Ray actor, its checkpoint folder holding the filled rows only (as the
    single-process buffers write it, so a checkpoint resumes in either mode)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        keep_filled_rows(self)


def driver_node_strategy() -> NodeAffinitySchedulingStrategy:
    """Place an actor on the driver's node (buffers: their checkpoint folders go to its disk)."""
    return NodeAffinitySchedulingStrategy(node_id=ray.get_runtime_context().get_node_id(), soft=False)


def make_ray_buffer(
    size: int, batch_size: int | None, per: PERConfig | None, without_replacement: bool, resources: dict
) -> RayReplayBuffer:
    """One buffer actor: prioritized with ``per``, else uniform (or without replacement).

    Args:
        size: transitions it holds.
        batch_size: default sample size (``None``: callers always pass one).
        per: prioritized-replay settings; ``None`` for uniform sampling.
        without_replacement: sample without replacement (the training buffer) when not prioritized.
        resources: Ray options of the actor (``num_cpus``, ...); it is pinned to the driver's node.
    """
    remote_config = {**resources, "scheduling_strategy": driver_node_strategy(), "max_restarts": 0}
    storage = partial(LazyTensorStorage, size, device="cpu")
    if per is None:
        return RayReplayBuffer(
            replay_buffer_cls=RayUniformBuffer, remote_config=remote_config, storage=storage,
            sampler=SamplerWithoutReplacement if without_replacement else RandomSampler, batch_size=batch_size,
        )
    # New transitions enter at the running max priority (TorchRL's default), as in the single-process path.
    return RayReplayBuffer(
        replay_buffer_cls=RayPrioritizedBuffer, remote_config=remote_config, storage=storage,
        alpha=per.alpha, beta=per.beta_start, eps=per.eps, batch_size=batch_size,
    )


class RayBuffers:
    """``data.replay``'s buffer maker for the distributed trainer: each buffer a Ray actor (``make_ray_buffer``)
    with the Ray options ``resources``; the offline transitions go to it from CPU memory."""

    device = "cpu"

    def __init__(self, batch_size: int, resources: dict):
        self.batch_size, self.resources = batch_size, resources

    def __call__(self, size: int, per: PERConfig | None, training: bool) -> RayReplayBuffer:
        # (the training buffer samples without replacement when not prioritized, as the local one does)
        return make_ray_buffer(size, self.batch_size, per, training, self.resources)
