"""A run's replay, built in one place for both trainers: the data buffers of ``data.mode`` (online, offline, or both,
mixed) and the training buffer, with PER where ``replay.prioritize`` puts it.

Where the buffers live is the caller's: ``LocalBuffers`` builds them in this process (the single-process trainer),
``distributed.buffers.RayBuffers`` as Ray actors (the distributed one). Either is a ``make(size, per, training)``
with the ``device`` the offline transitions are moved to before they go in.
"""
from __future__ import annotations

from typing import Protocol

from torchrl.data import ReplayBuffer

from qtopt_torchrl.data.buffers import PERConfig, make_data_buffer, make_training_buffer, training_buffer_size
from qtopt_torchrl.data.datasets import load_dataset
from qtopt_torchrl.data.mixing import MixedReplay
from qtopt_torchrl.data.nstep import stored_transitions
from qtopt_torchrl.envs import action_bounds


class Buffers(Protocol):
    device: object  # where the offline transitions are moved before they go in

    def __call__(self, size: int, per: PERConfig | None, training: bool) -> ReplayBuffer:
        """An empty buffer of ``size`` transitions: the training buffer (``training``) or a data buffer."""


class LocalBuffers:
    """Buffers in this process, their storage on ``device`` (``data.buffers``)."""

    def __init__(self, batch_size: int, device):
        self.batch_size, self.device = batch_size, device

    def __call__(self, size: int, per: PERConfig | None, training: bool) -> ReplayBuffer:
        make = make_training_buffer if training else make_data_buffer
        return make(size, self.batch_size, self.device, per)


def make_replay(cfg, per: PERConfig | None, online_share: float | None, dims: tuple[int, int], action_spec,
                n_step: int, buffers: Buffers) -> tuple[MixedReplay, ReplayBuffer]:
    """The data buffers (as one ``MixedReplay``) and the training buffer of the run ``cfg``.

    Args:
        cfg: the run's config (``data``, ``replay``, ``training.buffer_size``, ``batch_size``, ``env.id``, ``gamma``).
        per: the prioritized-replay settings (``Schedule.per``), for the buffers ``replay.prioritize`` names.
        online_share: the online fraction of a mixed batch at frame 0 (``Schedule.online_share(0)``; ``None``: 1).
        dims: the env's observation and action sizes (an offline dataset must have them).
        action_spec: the env's action spec (an old dataset's actions are checked against its box).
        n_step: ``stabilizers.n_step`` (an offline dataset's transitions must be the run's).
        buffers: where the buffers live (``LocalBuffers``, or the distributed trainer's Ray actors).
    """
    where = cfg.replay.get("prioritize", "none")
    data_per = per if where in ("data", "both") else None
    training_per = per if where in ("training", "both") else None
    online = offline = None
    if cfg.data.mode != "offline":
        online = buffers(cfg.replay.capacity, data_per, False)
    if cfg.data.mode in ("mixed", "offline"):
        low, high = action_bounds(action_spec)
        transitions, _ = load_dataset(  # (its n-step horizon and gamma must be this run's: check_serves)
            cfg.data.offline_path, env_id=cfg.env.id, observation_dim=dims[0], action_dim=dims[1],
            n_step=n_step, gamma=float(cfg.gamma), action_low=low, action_high=high,
        )
        # The keys of the online buffer's transitions, so that a mixed batch's two halves concatenate.
        transitions = stored_transitions(transitions, n_step)
        # Offline priorities start fresh (the paper saves none): every transition at priority 1.
        offline = buffers(transitions.numel(), data_per, False)
        offline.extend(transitions.to(buffers.device))
    data = MixedReplay(online, offline, 1.0 if online_share is None else online_share)
    training_size = training_buffer_size(
        cfg.batch_size, cfg.training.buffer_size, training_per is not None,
        int(cfg.replay.get("training_buffer_batches", 1)),
    )
    return data, buffers(training_size, training_per, True)
