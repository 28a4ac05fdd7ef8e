"""A parameter set swapped into a module for a ``with`` block: what TensorDict's ``params.to_module(module)`` does, at
a third of its cost. TensorDict's walks the module tree and builds the swap back at every call (65 µs at QT-Opt's
sizes, 150 on the loaded 2-core host, where an update makes three or four); ``params_in`` assigns the leaves into
the parameter and buffer slots found once per parameter set (45 µs there). ``tests/test_loss.py`` checks that it
puts every parameter set in the network as ``to_module`` does.
"""
from __future__ import annotations

import contextlib

from tensordict import TensorDictBase
from torch import nn


@contextlib.contextmanager
def params_in(module: nn.Module, params: TensorDictBase, cache: dict):
    """``params`` (a TensorDict of ``module``'s parameters and buffers, keyed as ``to_module`` keys them) in
    ``module`` for the ``with`` block.

    Args:
        module: the module whose slots take the leaves.
        params: the parameter set.
        cache: where the slots found for each parameter set are kept (one dict per module).
    """
    cached = cache.get(id(params))
    slots = cached[1] if cached is not None and cached[0] is params else None
    if slots is None:  # (dict, name) of each leaf: the module's _parameters or _buffers it lives in
        slots = []
        for key in params.keys(include_nested=True, leaves_only=True):
            key = key if isinstance(key, tuple) else (key,)  # (a top-level leaf's key is its name)
            owner = module
            for name in key[:-1]:
                owner = owner._modules[name]
            slots.append((owner._parameters if key[-1] in owner._parameters else owner._buffers, key[-1]))
        cache[id(params)] = (params, slots)
    leaves = list(params.values(include_nested=True, leaves_only=True))
    if len(leaves) != len(slots):
        raise RuntimeError("the critic's parameters changed their structure after the loss was built")
    old = [slots_of[name] for slots_of, name in slots]
    for (slots_of, name), leaf in zip(slots, leaves):
        slots_of[name] = leaf
    try:
        yield
    finally:
        for (slots_of, name), value in zip(slots, old):
            slots_of[name] = value
