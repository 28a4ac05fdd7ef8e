"""One update: what the trainer calls per gradient step, picked once at build time (``make_update``).

Both kinds are called alike, ``update() -> (loss, mean Q, mean target)`` of the step's batch, one gradient step a
call:

- ``GeneralUpdate``, the reference: every ``training.gpb`` steps a Bellman update (``bellman_step``), then each
  step samples the training buffer (or trains on the Bellman batch itself, where the training buffer would only
  hand it back reordered: ``BellmanUpdater.holds_one_batch``), takes the loss's gradient, steps the optimizer
  (the norm clip first) and the target networks, resamples a noisy critic's noise and routes the priorities;
- ``fast.update.PlainUpdate``, the same update on plain tensors where every setting allows it
  (``PlainUpdate.applies``: the default configuration with a loss whose backend scores on the fused kernel,
  ``fast.Backend.plain_update``: on an AMX CPU; the lean recipes' memory or proposal search on any fast backend).

Every setting the general path reads either works on the fast one or keeps it from being picked
(``tests/test_update.py``).
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDictBase

from qtopt_torchrl.bellman import BellmanUpdater
from qtopt_torchrl.data import combine_weights
from qtopt_torchrl.fast.update import PlainUpdate

Update = Callable[[], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]  # one gradient step: (loss, mean Q, mean target)


def bellman_step(bellman: BellmanUpdater) -> TensorDictBase | None:
    """One Bellman update: its batch, to train on, where the training buffer holds one batch
    (``holds_one_batch``: its write and read cost 0.6 ms of a 10 ms update at paper settings and only reorder the
    batch); else ``None``, the batch pushed into the training buffer."""
    if bellman.holds_one_batch:
        return bellman.update(push=False)
    bellman.update()
    return None


class GeneralUpdate:
    """The general update: one gradient step a call, a Bellman update before every ``gpb``-th.

    Args:
        loss, optimizer, target_updater: the loss module, its optimizer and the target networks' updater.
        bellman_update: one Bellman update, returning the batch to train on or ``None`` (``bellman_step``; the
            distributed trainer's fills the training buffer's actor).
        sample: a batch of the training buffer.
        gpb: gradient steps per Bellman update.
        route_priorities: sends a trained batch's priorities back to the buffers (``None``: no buffer is
            prioritized).
    """

    def __init__(self, loss, optimizer, target_updater, bellman_update: Callable[[], TensorDictBase | None],
                 sample: Callable[[], TensorDictBase], gpb: int = 1,
                 route_priorities: Callable[[TensorDictBase], None] | None = None):
        self.loss, self.optimizer, self.target_updater = loss, optimizer, target_updater
        self.bellman_update, self.sample, self.gpb = bellman_update, sample, gpb
        self.route_priorities = route_priorities
        self.steps = 0
        self.latest = None  # the last Bellman batch, where it is the one to train on

    def __call__(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if self.steps % self.gpb == 0:
            self.latest = self.bellman_update()
        self.steps += 1
        batch = self.latest if self.latest is not None else combine_weights(self.sample(), self.loss.tensor_keys)
        out = self.loss(batch)
        loss = out["loss_value"]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()  # (clipping the gradient norm to optim.max_grad_norm first)
        self.target_updater.step()
        self.loss.reset_noise()  # noisy nets: fresh noise after every gradient step
        if self.route_priorities is not None:
            self.route_priorities(batch)
        return loss.detach(), out["q_mean"], out["target_mean"]


def make_update(loss, optimizer, target_updater, bellman: BellmanUpdater, gpb: int = 1, *,
                bellman_update: Callable[[], TensorDictBase | None] | None = None,
                sample: Callable[[], TensorDictBase] | None = None,
                route_priorities: Callable[[TensorDictBase], None] | None = None, fast: bool = True) -> Update:
    """The update the trainer calls: ``PlainUpdate`` where ``fast`` and it applies (``PlainUpdate.applies``, from the
    components and the loss's backend, ``precision.*`` and the hardware), else ``GeneralUpdate`` (its ``bellman_update`` and ``sample``
    default to ``bellman_step`` and the Bellman updater's training buffer)."""
    if fast and PlainUpdate.applies(loss, optimizer, target_updater, bellman, gpb):
        return PlainUpdate(loss, optimizer, target_updater, bellman)
    if bellman_update is None:
        bellman_update = lambda: bellman_step(bellman)  # noqa: E731
    if sample is None:
        sample = lambda: bellman.training_buffer.sample()  # noqa: E731
    return GeneralUpdate(loss, optimizer, target_updater, bellman_update, sample, gpb, route_priorities)
