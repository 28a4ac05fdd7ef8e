"""The fast paths, behind two seams; the critics, the CEM and the losses hold only the reference code.

1. The scorer (``make_scorer``, ``fast.scorers``): a critic and states -> a function of candidate actions
   returning Q. Picked from the critic's score head and layers, ``precision.cem`` / ``precision.fused`` /
   ``precision.compile`` and the hardware: the fused AMX kernel (``fast.kernel``, ``fused_mlp.c``), which runs
   the whole CEM too; oneDNN's fused calls; the broadcast bf16 / fp32 pass; per-fraction scoring for IQN's
   first-layer embedding; else the critic's own plain-PyTorch ``scorer``.
2. The update (``fast.update``): one gradient step. ``PlainUpdate`` is the default configuration's on plain
   tensors; ``qtopt_torchrl.update.make_update`` picks it, or the general update, once, at build time.

Beside them, what the losses call in place of the module's own pass, each falling back to it where it does not
apply: ``fast.plain.q_value`` (a plain ReLU critic's Q as one addmm a layer), ``fast.quantile`` (IQN's head and
the quantile Huber loss on the kernels).

``fast.kernel``, ``fast.plain`` and ``fast.scorers`` read critics through their layers and ``score_head`` and
import nothing else of the package (they sit below ``modules``); ``fast.quantile`` and ``fast.update`` sit above
``modules`` and ``objectives`` respectively and are imported only by the losses and ``qtopt_torchrl.update``.
"""
from __future__ import annotations

from qtopt_torchrl.fast.kernel import fused_scoring
from qtopt_torchrl.fast.scorers import compile_scoring, make_scorer, scoring_dtype

__all__ = ["compile_scoring", "fused_scoring", "make_scorer", "scoring_dtype"]
