"""n-step returns on collected rollouts (Rainbow's multi-step targets; the one component the paper did not try).

A transition ``(s_t, a_t)`` becomes ``(s_t, a_t, R, s_{t+m}, terminated_{t+m-1}, discount = gamma^m)`` with
``R = sum_{k<m} gamma^k r_{t+k}`` and ``m = min(n, steps left in the episode within the rollout)``: the window
stops at the step that ends the episode (``done``: termination or truncation) and at the rollout's end. The
target then bootstraps ``discount * (1 - terminated) * Q(s_{t+m}, a*)``: a window that reaches a termination
does not bootstrap, one that reaches a truncation or the rollout's end bootstraps from its last state (as a
truncated 1-step transition does).

TorchRL's ``MultiStepTransform`` was the first choice; in torchrl 0.14 a window that reaches a termination keeps
``terminated = False`` and its ``nonterminal`` flag true (it would bootstrap from the terminal state), so this
computes the same returns itself and takes the termination of the window's last step.

The loop steps its envs one batched step at a time: ``NStepWindows`` keeps the last ``n - 1`` steps and turns each
new one into the n-step transitions of the step ``n - 1`` back, whose window is then complete.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from qtopt_torchrl.data.buffers import select_transitions
from qtopt_torchrl.objectives.stabilizers import DISCOUNT_KEY


def n_step_rollout(rollout: TensorDictBase, n: int, gamma: float) -> TensorDictBase:
    """n-step transitions of a rollout ``[T]`` or ``[E, T]`` (time last), as a new tensordict of its shape with
    ``("next", "reward")``, ``("next", "observation")``, ``("next", "terminated")`` replaced and ``discount``
    added; the rollout itself is left as it was (its returns and done flags still describe single steps).

    Args:
        rollout: a collector's batch: ``observation``, ``action``, ``("next", ...)`` observation, reward,
            done and terminated.
        n: the most steps a return sums (1: the transitions as they were, with ``discount = gamma``).
        gamma: discount.
    """
    if n < 1:
        raise ValueError(f"stabilizers.n_step={n} must be >= 1")
    out = rollout.clone(recurse=False)  # (new entries set below, the rollout's tensors untouched)
    nxt = rollout.get("next")
    reward, done = nxt.get("reward"), nxt.get("done")
    squeeze = reward.shape == rollout.shape  # reward [.., T] or [.., T, 1]
    r = reward if squeeze else reward.squeeze(-1)
    done, terminated0 = done.reshape(r.shape), nxt.get("terminated").reshape(r.shape)
    next_obs0 = nxt.get("observation")
    length = r.shape[-1]
    ret, discount = r.clone(), torch.full_like(r, gamma)
    next_obs, terminated = next_obs0.clone(), terminated0.clone()
    going = ~done  # the window from t continues past its current last step
    for k in range(1, min(n, length)):
        extend = going[..., : length - k]
        ret[..., : length - k] += torch.where(extend, r[..., k:] * gamma**k, torch.zeros_like(extend, dtype=r.dtype))
        discount[..., : length - k] = torch.where(extend, discount[..., : length - k] * gamma, discount[..., : length - k])
        next_obs[..., : length - k, :] = torch.where(extend.unsqueeze(-1), next_obs0[..., k:, :], next_obs[..., : length - k, :])
        terminated[..., : length - k] = torch.where(extend, terminated0[..., k:], terminated[..., : length - k])
        going = torch.cat([extend & ~done[..., k:], torch.zeros_like(going[..., length - k:])], -1)
    out_next = nxt.clone(recurse=False)
    out_next.set("reward", ret if squeeze else ret.unsqueeze(-1))
    out_next.set("observation", next_obs)
    out_next.set("terminated", terminated.reshape(nxt.get("terminated").shape))
    out.set("next", out_next)
    out.set(DISCOUNT_KEY, discount.reshape(reward.shape))
    return out


def stored_transitions(transitions: TensorDictBase, n: int) -> TensorDictBase:
    """Flat transitions with the keys every data buffer of a run holds: ``TRANSITION_KEYS``, and with n-step
    returns (``n`` > 1) each one's ``discount`` (``gamma^m``), which its target bootstraps with wherever it goes
    (online, offline, a mixed batch, a saved dataset)."""
    stored = select_transitions(transitions)
    if n > 1:
        stored.set(DISCOUNT_KEY, transitions.get(DISCOUNT_KEY).reshape(-1, 1))
    return stored


class NStepWindows:
    """The data buffer's transitions of each batched env step, in the order the loop takes the steps.

    Args:
        n: ``stabilizers.n_step`` (1: each step's own transitions).
        gamma: the discount the returns are summed with.
    """

    def __init__(self, n: int, gamma: float):
        self.n, self.gamma = n, gamma
        self.pending: list[TensorDictBase] = []  # the last n - 1 steps, whose windows are not complete yet

    def transitions(self, step: TensorDictBase) -> TensorDictBase | None:
        """The step's own transitions, or (n > 1) the n-step transitions of the step n - 1 steps back, whose window
        (its env's next n steps, cut at the episode's end) is now complete; ``None`` while the first n - 1 steps
        are pending."""
        n = self.n
        if n == 1:
            return select_transitions(step)
        self.pending = [*self.pending[-(n - 1):], step]
        if len(self.pending) < n:
            return None
        window = n_step_rollout(torch.stack(self.pending, dim=-1), n, self.gamma)[..., 0]
        return stored_transitions(window, n)
