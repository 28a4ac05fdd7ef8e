"""``Backend``: which code a run computes with, chosen once (``Backend.choose``) from ``precision.*`` and the
hardware, and handed to the CEM actor and the losses, which ask it for what they compute.

What it chooses, from what the code checks (``fast.kernel.cpu_flags`` through ``scoring_dtype``, whether the fused
kernel built and passed its probe, whether oneDNN runs the fused bf16 calls):

- the CEM's scoring dtype (``precision.cem``: fp32, bf16, or ``auto``: bf16 where the hardware runs it natively);
- its scoring path (``scoring``): ``fused``, the fused AMX kernel (bf16 on an AMX CPU, ``precision.fused``);
  ``onednn``, oneDNN's fused bf16 calls (bf16 on other CPUs whose oneDNN has them, or ``precision.fused=false``);
  ``generic``, the broadcast fp32 / bf16 pass (fp32, CUDA); ``reference``, the critic's own plain-PyTorch scorer;
- whether the fused kernels run for the losses too (``fused``: IQN's head, the quantile Huber loss, in fp32);
- whether ``torch.compile`` compiles the CEM where it pays (``compile``, ``precision.compile``);
- hence whether the plain update may run (``plain_update``: the kernel's CEM, ``fast.update.PlainUpdate``).

A fast backend (any ``scoring`` but ``reference``) also computes the losses' critic passes on plain tensors
(``fast.plain``). What fits a given critic is then read off it where it is scored (its ``score_head`` and layers,
``fast.scorers``; the kernel's widths), each path falling back to the next one and last to the reference.

The reference backend (``Backend.reference``, ``REFERENCE``) computes with the modules' own passes and torch's
formulas only: what a CEM actor or a loss built without a backend uses (tests build them directly). The trainer and
the distributed workers choose theirs with ``Backend.from_config``.

What it asks of the code above ``fast`` (the critics' own scorer, the formula of the quantile Huber loss), it
imports where it is called: ``modules`` and ``objectives`` import this module.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import torch
from torch import nn

from qtopt_torchrl.fast import kernel, quantile, scorers
from qtopt_torchrl.fast.plain import q_value
from qtopt_torchrl.fast.scorers import Scorer, scoring_dtype

SCORINGS = ("fused", "onednn", "generic", "reference")


@dataclass(frozen=True)
class Backend:
    """Which code computes the CEM's scores and the losses' passes (the module's docstring).

    Args:
        scoring: the CEM's scoring path: ``fused``, ``onednn``, ``generic`` or ``reference`` (for a critic the path
            does not fit, the next one: the kernel's widths, oneDNN's input width, a critic without a linear score
            head over a ReLU torso).
        dtype: the scoring dtype: ``None`` (fp32) or ``torch.bfloat16``.
        device: the device type it was chosen for (``cpu``, ``cuda``).
        fused: the fused AMX kernels run (``precision.fused``, an AMX CPU, the kernel built): for the CEM in bf16
            (``scoring="fused"``), IQN's head and the quantile Huber loss.
        onednn: oneDNN's fused bf16 calls run (bf16 on a CPU whose oneDNN has them).
        compile: ``torch.compile`` the targets' CEM over the oneDNN scorer and the broadcast scorer's element-wise
            stages (``precision.compile``; eager from the first compilation that fails).
    Build it with ``choose`` (or ``reference``); the fields say what was chosen.
    """

    scoring: str = "reference"
    dtype: torch.dtype | None = None
    device: str = "cpu"
    fused: bool = False
    onednn: bool = False
    compile: bool = False
    # (whether a compilation failed: then compiling stops, as the first warning says; not part of the choice)
    _compile_failed: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.scoring not in SCORINGS:
            raise ValueError(f"Backend.scoring={self.scoring!r} is not one of {', '.join(SCORINGS)}")
        if self.dtype not in (None, torch.bfloat16):
            raise ValueError(f"Backend.dtype={self.dtype} must be None (fp32) or torch.bfloat16")
        if self.scoring == "reference" and (self.fused or self.onednn or self.compile):
            raise ValueError("the reference backend runs none of the fast paths (fused, onednn, compile)")
        if (self.fused or self.onednn) and self.device != "cpu":
            raise ValueError("the fused kernels and oneDNN's calls run on the CPU")
        if self.onednn and self.dtype is not torch.bfloat16:
            raise ValueError("oneDNN's fused calls score in bf16 (dtype=torch.bfloat16)")
        if self.scoring == "fused" and not (self.fused and self.dtype is torch.bfloat16):
            raise ValueError("scoring=fused needs the fused kernels (fused=True) and bf16 (dtype=torch.bfloat16)")
        if self.scoring == "onednn" and not self.onednn:
            raise ValueError("scoring=onednn needs oneDNN's fused calls (onednn=True)")

    @classmethod
    def choose(cls, precision: str = "fp32", device: torch.device | str = "cpu", fused: bool = True,
               compile: bool = False, fast: bool = True) -> Backend:
        """The backend of ``precision`` (``precision.cem``: ``auto``, ``fp32``, ``bf16``), ``fused``
        (``precision.fused``) and ``compile`` (``precision.compile``) on ``device`` here: the fastest paths that
        run (the module's docstring); with ``fast`` false the reference's, in ``precision``'s dtype."""
        device = torch.device(device)
        dtype = scoring_dtype(precision, device)
        if not fast:
            return cls("reference", dtype, device.type)
        cpu = device.type == "cpu"
        kernels = bool(fused) and cpu and kernel.available()
        onednn = cpu and dtype is torch.bfloat16 and scorers.onednn_works()
        scoring = "fused" if kernels and dtype is torch.bfloat16 else "onednn" if onednn else "generic"
        return cls(scoring, dtype, device.type, kernels, onednn, bool(compile))

    @classmethod
    def from_config(cls, precision, device: torch.device | str) -> Backend:
        """The backend of a config's ``precision`` block (``cem``, ``fused``, ``compile``) on ``device``: what the
        trainer and the distributed workers run with."""
        return cls.choose(precision.cem, device, fused=bool(precision.get("fused", True)),
                          compile=bool(precision.get("compile", False)))

    @classmethod
    def reference(cls, precision: str = "fp32", device: torch.device | str = "cpu") -> Backend:
        """The reference backend, scoring in ``precision``'s dtype on ``device``: the modules' own passes and torch's
        formulas only."""
        return cls.choose(precision, device, fast=False)

    @property
    def fast(self) -> bool:
        """Whether this is a fast backend (anything but the reference)."""
        return self.scoring != "reference"

    @property
    def plain_update(self) -> bool:
        """Whether the plain update (``fast.update.PlainUpdate``) may run: its target CEM is the fused kernel's."""
        return self.scoring == "fused"

    @property
    def compiling(self) -> bool:
        """Whether ``torch.compile`` is on and has not failed."""
        return self.compile and not self._compile_failed

    def compile_failed(self, what: str, err: Exception) -> None:
        """A ``torch.compile`` failure (no C++ compiler, an unsupported backend): say so once and stop compiling, so
        every compiled path of this backend runs eagerly."""
        warnings.warn(f"precision.compile: compiling {what} failed ({type(err).__name__}); it runs eagerly")
        self._compile_failed["failed"] = True

    # What the CEM actor and the losses ask of it.

    def scorer(self, critic: nn.Module, observation: torch.Tensor) -> Scorer:
        """The CEM scorer of ``critic`` (a critic network) for states ``observation [B, obs]``: ``actions [B, S, A] ->
        scores [B, S]`` (fp32), on the fastest path this backend runs that fits the critic (``fast.scorers``), else
        the critic's own (``modules.critic.module_scorer``)."""
        if self.fast:
            scorer = scorers.fast_scorer(critic, observation, self)
            if scorer is not None:
                return scorer
        from qtopt_torchrl.modules.critic import module_scorer  # (deferred: modules imports this module)

        return module_scorer(critic, observation, self.dtype)

    def compiled_target_cem(self, network: nn.Module, observation: torch.Tensor, low: torch.Tensor,
                            high: torch.Tensor, config, search) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The Bellman targets' CEM ``search`` (``modules.cem.cem_maximize``) with ``config`` and theta1's fp32 Q at
        its actions, ``(a* [B, A], Q [B])``, from one compiled graph where this backend compiles and the critic takes
        it (``fast.scorers.compiled_target_cem``); ``None`` elsewhere (the loss then runs the CEM itself)."""
        if not self.compiling:
            return None
        return scorers.compiled_target_cem(network, observation, self, low, high, config, search)

    def q(self, network: nn.Module, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``network(observation, action)`` ``[B, 1]``: on plain tensors for a plain critic and a flat batch
        (``fast.plain.q_value``) on a fast backend."""
        if self.fast:
            return q_value(network, observation, action)
        return network(observation, action)

    def quantiles(self, critic: nn.Module, observation: torch.Tensor, action: torch.Tensor, taus=None,
                  num_taus: int = 32):
        """``critic.quantiles(observation, action, taus, num_taus)``: ``(z [*B, T], taus)``; on a fast backend an IQN
        critic's torso on plain tensors and its head on the fused kernel where that runs (``fast.quantile``)."""
        if self.fast:
            return quantile.quantiles(critic, observation, action, taus=taus, num_taus=num_taus, fused=self.fused)
        return critic.quantiles(observation, action, taus=taus, num_taus=num_taus)

    def lagged_quantiles(self, loss, network: nn.Module, next_obs: torch.Tensor, a_star: torch.Tensor,
                         num_taus: int):
        """theta1's and theta2's quantiles of ``loss`` (a ``QuantileQTOptLoss`` over ``network``) at ``(s', a*)`` at the
        same ``num_taus`` fresh fractions, ``(z1, z2)``, from one pass of the fused kernel where it runs
        (``fast.quantile.lagged_quantiles``); ``None`` elsewhere (the loss then makes the two passes)."""
        if not (self.fast and self.fused):
            return None
        return quantile.lagged_quantiles(loss, network, next_obs, a_star, num_taus)

    def quantile_huber(self, pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor,
                       kappa: float = 1.0) -> torch.Tensor:
        """``objectives.functional.quantile_huber_loss`` ``[B]``: on the fused kernel where it runs
        (``fast.quantile.fused_quantile_huber_loss``), else the formula."""
        if self.fast and self.fused:
            loss = quantile.fused_quantile_huber_loss(pred, target, taus, kappa)
            if loss is not None:
                return loss
        from qtopt_torchrl.objectives.functional import quantile_huber_loss  # (deferred: objectives imports this)

        return quantile_huber_loss(pred, target, taus, kappa)


REFERENCE = Backend()  # the reference backend in fp32: what a CEM actor or a loss built without one uses
