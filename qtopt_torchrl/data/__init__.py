"""Replay: the data buffer(s) the collector fills and the training buffer the Bellman updater fills."""
from qtopt_torchrl.data.buffers import (
    PERConfig,
    TRANSITION_KEYS,
    combine_weights,
    is_prioritized,
    loss_keys,
    make_data_buffer,
    make_training_buffer,
    route_priorities,
    select_transitions,
    set_beta,
    training_buffer_size,
)

__all__ = [
    "PERConfig",
    "TRANSITION_KEYS",
    "combine_weights",
    "is_prioritized",
    "loss_keys",
    "make_data_buffer",
    "make_training_buffer",
    "route_priorities",
    "select_transitions",
    "set_beta",
    "training_buffer_size",
]
