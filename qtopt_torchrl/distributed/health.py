"""When a failing worker may be given work again, and when to stop waiting for it.

A worker's task fails when its actor died (Ray restarts it: its start-up imports torch and TorchRL, seconds,
more on a busy machine) or is unreachable. Work sent to it at once would fail at once, so each failure puts
its slot in a backoff (0.5 s, doubling, at most ``RETRY_MAX_S``); a finished task ends it. A slot that fails
more than ``max_restarts + 1`` tasks in a row, or fails every task for ``RESTART_PATIENCE_S``, stops the run.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from qtopt_torchrl.errors import RunStopped

RETRY_MAX_S = 5.0  # the longest wait before resubmitting work to a worker whose tasks fail
RESTART_PATIENCE_S = 300.0  # a worker failing every task this long (no finished one) stops the run


@dataclass
class _Slot:
    failures: int = 0  # failed tasks since its last finished one
    failing_since: float | None = None
    ready_at: float = 0.0  # when it may be given work again


class WorkerHealth:
    """The failed tasks of each worker slot (``kind``, ``slot``) since its last finished one.

    Args:
        max_restarts: ``distributed.max_restarts``; -1 lets a slot fail any number of tasks in a row (the
            patience still applies).
    """

    def __init__(self, max_restarts: int):
        self.max_restarts = int(max_restarts)
        self._slots: dict[tuple[str, int], _Slot] = {}

    def _slot(self, kind: str, slot: int) -> _Slot:
        return self._slots.setdefault((kind, slot), _Slot())

    def failures(self, kind: str, slot: int) -> int:
        return self._slot(kind, slot).failures

    def ready_at(self, kind: str, slot: int) -> float:
        """The ``time.monotonic()`` at which the slot's backoff ends (in the past when it has none)."""
        return self._slot(kind, slot).ready_at

    def answered(self, kind: str, slot: int) -> None:
        """A task of the slot finished: its failures and backoff are forgotten."""
        self._slots[(kind, slot)] = _Slot()

    def failed(self, kind: str, slot: int, err: Exception) -> None:
        """A task of the slot failed with ``err``: back off, or stop the run (``RunStopped``) past the limits."""
        state = self._slot(kind, slot)
        now = time.monotonic()
        state.failures += 1
        if state.failing_since is None:
            state.failing_since = now
        state.ready_at = now + min(0.5 * 2 ** (state.failures - 1), RETRY_MAX_S)
        name, limit = kind[:-1], self.max_restarts
        if limit >= 0 and state.failures > limit + 1:
            raise RunStopped(
                f"{name} {slot} kept failing ({type(err).__name__}) after distributed.max_restarts="
                f"{limit} restarts; see the Ray worker logs (distributed.worker_logs=true)"
            ) from err
        if now - state.failing_since > RESTART_PATIENCE_S:
            raise RunStopped(
                f"{name} {slot} kept failing ({type(err).__name__}) for {now - state.failing_since:.0f} s without "
                f"one finished task (distributed.max_restarts={limit}); see the Ray worker logs "
                f"(distributed.worker_logs=true)"
            ) from err
