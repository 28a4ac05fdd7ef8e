"""``stabilizers`` in the config: the stabilisers TD3 put on actor-critic methods, as options of ``QTOptLoss``.

The diagnosis of docs/learning.md: the critic cannot rank actions while the max in its target chases its own
errors. Target smoothing, an independent twin critic and n-step returns attack that loop; ``QTOptLoss`` runs
each (its module docstring says where in the target), and all are off in vanilla QT-Opt. ``Stabilizers`` reads
and checks the block (its dataclass lives in the torch-free ``qtopt_torchrl.settings``, which ``config.validate``
reads; re-exported here); ``DISCOUNT_KEY`` is where an n-step transition keeps its own discount ``gamma^m``.
"""
from __future__ import annotations

import copy

from torch import nn

from qtopt_torchrl.settings import Stabilizers  # noqa: F401  (re-exported)

DISCOUNT_KEY = "discount"


def independent_copy(critic: nn.Module) -> nn.Module:
    """A copy of ``critic`` with freshly initialised weights (each layer's own ``reset_parameters``)."""
    twin = copy.deepcopy(critic)
    for module in twin.modules():
        if module is not twin and hasattr(module, "reset_parameters"):
            module.reset_parameters()
    return twin
