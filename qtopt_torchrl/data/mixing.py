"""Online and offline data feeding one Bellman batch (the paper's mixed policy, section 4).

``MixedReplay`` follows the shape of TorchRL's ``OfflineToOnlineReplayBuffer`` (``extend`` goes to
the online buffer, ``sample`` draws an exact split per batch) but keeps two ordinary TorchRL buffers,
either of which may be prioritized, and tags every sample with its source and index so that
priorities can be routed back; TorchRL's class has neither prioritized sampling nor the routing.

Importance weights of a mixed batch. Each prioritized buffer normalises its weights ``(N_s P_s(i))^-beta``
by its own largest one, so the two halves of a batch would be on unrelated scales: one stale offline
transition at a tiny priority shrinks every offline weight. ``sample`` puts both halves on one scale,
dividing every weight by the largest of the two buffers' largest weights. Then (at beta = 1, and for
any beta with equal priorities) each half's weighted sum estimates its buffer's uniform mean, and the
online share of the gradient follows ``online_fraction`` in expectation.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

from qtopt_torchrl.data.buffers import MAX_WEIGHT_KEY, SAMPLER_WEIGHT_KEY, loss_keys, rename

ONLINE, OFFLINE = 0, 1  # data_source ids


@dataclass(frozen=True)
class OnlineFraction:
    """Online share of each batch: linear from ``start`` to ``end`` over the first ``ramp_fraction``
    of training, then constant (paper: 0 -> 0.5 over the first 50%)."""

    start: float = 0.0
    end: float = 0.5
    ramp_fraction: float = 0.5

    def __call__(self, progress: float) -> float:
        if self.ramp_fraction <= 0:
            return self.end
        t = min(max(progress / self.ramp_fraction, 0.0), 1.0)
        return self.start + (self.end - self.start) * t


class MixedReplay:
    """The data buffers behind the Bellman updater: ``online`` (source 0) and ``offline`` (source 1).

    Args:
        online: the buffer the collector fills (``None`` in offline mode).
        offline: the buffer holding an offline dataset (``None`` in online mode).
        online_fraction: the online share of each batch (set by the trainer as training goes on).
    """

    def __init__(self, online: ReplayBuffer | None, offline: ReplayBuffer | None, online_fraction: float = 1.0):
        if online is None and offline is None:
            raise ValueError("MixedReplay needs an online or an offline buffer")
        self.online, self.offline = online, offline
        self.online_fraction = online_fraction if offline is not None else 1.0

    @property
    def buffers(self) -> list[ReplayBuffer | None]:
        """The buffers indexed by ``data_source``."""
        return [self.online, self.offline]

    def __len__(self) -> int:
        return sum(len(b) for b in self.buffers if b is not None)

    def extend(self, transitions: TensorDictBase):
        if self.online is None:
            raise RuntimeError("offline mode collects nothing: there is no online buffer to extend")
        return self.online.extend(transitions)

    def online_count(self, batch_size: int) -> int:
        """Online samples in a batch of ``batch_size``: exact, ``round(fraction * batch_size)``."""
        if self.online is None or len(self.online) == 0:
            return 0
        if self.offline is None:
            return batch_size
        return int(round(self.online_fraction * batch_size))

    def sample(self, batch_size: int, keys=None) -> TensorDictBase:
        """A batch with ``online_count`` online and the rest offline samples, tagged with
        ``data_source`` and ``data_index``, the importance weights (prioritized buffers) under
        ``priority_weight``: the names of ``keys``, a loss's ``tensor_keys`` (``None``: the defaults)."""
        keys = loss_keys(keys)
        n_online = self.online_count(batch_size)
        parts = []
        for source, buffer, n in ((ONLINE, self.online, n_online), (OFFLINE, self.offline, batch_size - n_online)):
            if n == 0 or buffer is None:
                continue
            with warnings.catch_warnings():  # the split changes from batch to batch, by design
                warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
                part = buffer.sample(n)
            part.set(keys.data_index, part.pop("index"))
            part.set(keys.data_source, torch.full(part.shape, source, dtype=torch.long, device=part.device))
            parts.append(rename(part, SAMPLER_WEIGHT_KEY, keys.priority_weight))
        scales = [part.pop(MAX_WEIGHT_KEY, None) for part in parts]
        if len(parts) > 1 and all(s is not None for s in scales):  # one scale for both halves' weights
            largest = max(float(s[0]) for s in scales)
            for part, scale in zip(parts, scales):
                weight = part.get(keys.priority_weight)
                part.set(keys.priority_weight, weight * (scale.reshape(weight.shape) / largest))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=0)
