"""The divergence guard: a run stops, with one line and nothing of the bad state saved, when its loss, its parameters
or its Q estimates become non-finite or leave the bound a sane critic stays within (README: "Divergence").

The bound is ``Q_BOUND_FACTOR x max(1, max |r| seen) x horizon``: a return sums at most ``horizon`` rewards, each at
most the largest seen (the ``reward_max`` of the run's ``RunState``, which the trainer raises as data comes in).
"""
from __future__ import annotations

import math
from pathlib import Path

import torch

from qtopt_torchrl.checkpoint import RunState, describe_disk
from qtopt_torchrl.config import RESUMABLE
from qtopt_torchrl.errors import RunStopped

Q_BOUND_FACTOR = 100.0  # |Q| beyond 100 x max|r| x horizon is divergence (README: "Divergence")


class TrainingDiverged(RunStopped):
    """The loss, the parameters or the Q estimates became non-finite or left ``q_bound``; nothing of
    that state is saved, and the message says what is on disk."""


class DivergenceGuard:
    """Checks a run's numbers after each rollout's updates and before each checkpoint.

    Args:
        cfg: the run's config (``gamma``, ``optim``: the bound's horizon and the remedy the message names).
        run_dir: the run's directory (the message says what of it is intact).
        episode_cap: the longest episode (the horizon at ``gamma = 1``).
        loss, optimizer: whose tensors must stay finite.
        data: the run's data buffers (``MixedReplay``): a local offline buffer's rewards count from the start.
        state: the run's counters: ``reward_max`` (the bound's scale), ``frames`` and ``updates`` (the message's).
    """

    def __init__(self, cfg, run_dir: Path, episode_cap: int, loss, optimizer, data, state: RunState):
        self.cfg, self.run_dir, self.episode_cap = cfg, Path(run_dir), episode_cap
        self.loss, self.optimizer, self.data, self.state = loss, optimizer, data, state
        self._offline_rewards_seen = False

    def horizon(self) -> tuple[float, str]:
        """The steps a return sums, in the bound's words: ``1 / (1 - gamma)``, or at gamma = 1 the episode cap (an
        undiscounted return sums at most an episode)."""
        gamma = float(self.cfg.gamma)
        if gamma < 1:
            return 1 / (1 - gamma), "/ (1 - gamma)"
        return float(self.episode_cap), f"x the episode cap {self.episode_cap} (gamma = 1)"

    def q_bound(self) -> float:
        """The largest ``|Q|`` (and Bellman target) a sane critic reaches: ``Q_BOUND_FACTOR`` times the largest
        reward summed over the horizon, ``max(1, max |r| seen) x horizon()``."""
        state = self.state
        if self.data.offline is not None and not self._offline_rewards_seen:
            self._offline_rewards_seen = True
            try:  # a local offline buffer: its rewards count from the start (a Ray actor's do not)
                rewards = self.data.offline.storage[: len(self.data.offline)]["next", "reward"]
                state.reward_max = max(state.reward_max, rewards.abs().max().item())
            except Exception:  # noqa: BLE001
                pass
        return Q_BOUND_FACTOR * max(1.0, state.reward_max) * self.horizon()[0]

    def check(self, values: torch.Tensor, first_update: int) -> None:
        """Stop when a rollout's losses, mean Q estimates or mean targets (``values`` ``[3, U]``, one
        column per update) or the parameters are non-finite or beyond ``q_bound``: one sync per rollout."""
        bound = self.q_bound()
        bad = ~torch.isfinite(values)
        bad[1:] |= values[1:].abs() > bound
        if bad.any():
            column = int(bad.any(0).nonzero()[0])
            row = int(bad[:, column].nonzero()[0])
            value = values[row, column].item()
            what = ("the loss", "the mean Q estimate", "the mean Bellman target")[row]
            beyond = "" if not math.isfinite(value) or row == 0 else (
                f", beyond the bound |Q| <= {bound:.4g} = {Q_BOUND_FACTOR:g} x max(1, max|r| = "
                f"{self.state.reward_max:.3g}) {self.horizon()[1]}"
            )
            self.diverged(f"{what} became {value:.4g}{beyond}", first_update + column + 1)
        self.check_parameters()

    def check_parameters(self, update: int | None = None) -> None:
        """The critic's, the targets' and the optimizer's tensors are all finite (before any checkpoint)."""
        tensors = [t for t in self.loss.state_dict().values() if torch.is_tensor(t) and t.is_floating_point()]
        for state in self.optimizer.state_dict().get("state", {}).values():
            tensors += [t for t in state.values() if torch.is_tensor(t) and t.is_floating_point()]
        if tensors and not bool(torch.stack([t.isfinite().all() for t in tensors]).all()):
            self.diverged("the parameters became non-finite", self.state.updates if update is None else update)

    def diverged(self, what: str, update: int) -> None:
        saved = describe_disk(self.run_dir)
        optim = self.cfg.optim
        clip = " and optim.max_grad_norm=10" if optim.max_grad_norm is None else ""
        resumable = ", ".join(k.rstrip(".") + (".*" if k.endswith(".") else "") for k in RESUMABLE)
        # (resume=true is no remedy: it may not change optim.*, and the same rate diverges again)
        raise TrainingDiverged(
            f"training diverged: {what} at update {update} (frame {self.state.frames}); nothing of this state was "
            f"saved, {saved}: start a fresh run in a new hydra.run.dir with a lower optim.lr (this run's is "
            f"{optim.lr:g}: try {optim.lr / 10:g}){clip}; resume=true would diverge again (it may change only "
            f"{resumable})"
        )
