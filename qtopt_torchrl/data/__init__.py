"""Replay: the data buffer(s) the collector fills and the training buffer the Bellman updater fills."""
from qtopt_torchrl.data.buffers import (
    TRANSITION_KEYS,
    make_data_buffer,
    make_training_buffer,
    select_transitions,
)

__all__ = ["TRANSITION_KEYS", "make_data_buffer", "make_training_buffer", "select_transitions"]
