"""The fast paths, behind one object chosen once: the ``Backend`` (``fast.backend``); the critics, the CEM and the
losses hold only the reference code, and ask their backend for what they compute.

``Backend.choose`` (``Backend.from_config`` from the config's ``precision`` block) is the one place that picks the
fast code from ``precision.cem`` / ``precision.fused`` / ``precision.compile`` and the hardware: the CEM's scoring path
and dtype, whether the fused AMX kernels run, whether ``torch.compile`` is on, whether the plain update may run. The
trainer and the distributed workers choose one and hand it to the CEM actor and the losses (``modules.make_actor``,
``objectives.make_loss``); an actor or a loss built without one computes with the reference (``REFERENCE``).

Behind it, the two seams:

1. The scorer (``Backend.scorer``, ``fast.scorers``): a critic and states -> a function of candidate actions
   returning Q, from the critic's score head and layers and the backend's path: the fused AMX kernel
   (``fast.kernel``, ``fused_mlp.c``), which runs the whole CEM too; oneDNN's fused calls; the broadcast bf16 / fp32
   pass; per-fraction scoring for IQN's first-layer embedding; else the critic's own plain-PyTorch ``scorer``.
2. The update (``fast.update``): one gradient step. ``PlainUpdate`` is the default configuration's on plain
   tensors; ``qtopt_torchrl.update.make_update`` picks it, or the general update, once, at build time, where the
   loss's backend allows it (``Backend.plain_update``).

Beside them, what the losses ask the backend in place of the module's own pass: ``Backend.q`` (a plain ReLU critic's
Q as one addmm a layer, ``fast.plain``), ``Backend.quantiles`` / ``lagged_quantiles`` / ``quantile_huber`` (IQN's head
and the quantile Huber loss on the kernels, ``fast.quantile``), ``Backend.compiled_target_cem``.

``fast.kernel``, ``fast.plain``, ``fast.scorers``, ``fast.quantile`` and ``fast.backend`` read critics through their
layers and ``score_head`` and import nothing else of the package at import time (they sit below ``modules``, which
imports the backend); ``fast.update`` sits above ``objectives`` and is imported only by ``qtopt_torchrl.update``.
"""
from __future__ import annotations

from qtopt_torchrl.fast.backend import REFERENCE, Backend, Scorer

__all__ = ["REFERENCE", "Backend", "Scorer"]
