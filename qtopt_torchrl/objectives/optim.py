"""The critic's optimizer: Adam whose step clips the gradients' global norm first (``optim.max_grad_norm``).

At QT-Opt's sizes a gradient step's bookkeeping costs more than its arithmetic. ``clip_grad_norm_`` followed by
``Adam.step`` took 0.45 ms of a 6 ms update (``benchmarks/profile_update.py``, session 5): a separate pass that
scales every gradient, and ``Optimizer.step``'s per-call Python (hooks, grouping the tensors by device and
dtype, per-step checks) around a 50 µs kernel. ``ClippedAdam`` calls torch's fused Adam kernel directly and
folds the clip into it: the kernel divides each gradient by its ``grad_scale`` argument (there for unscaling
mixed-precision gradients), and ``scale = max(1, (norm + 1e-6) / max_norm)`` is the inverse of the factor
``clip_grad_norm_`` multiplies by. 0.12 ms for both.

The direct call needs what it replaces to be trivial: one parameter group, torch's fused kernel, no amsgrad
and Adam's state already made (the first step goes through ``Adam.step``). Step hooks run either way: torch
wraps every optimizer class's ``step`` in their caller. Otherwise the step
is ``clip_grad_norm_`` then ``Adam.step``, as before. The arithmetic is Adam's either way; only the
clip's rounding differs (a division by ``scale`` where ``clip_grad_norm_`` multiplies by its inverse).

Torch's fused kernel checks no shapes: a state dict of another critic (a checkpoint of another agent) loads
without complaint and the kernel then writes past its tensors (``free(): invalid size``, or a segfault). That
holds for ``torch.optim.Adam(fused=True)``'s own step as well, so going through it would not help: every step
here (direct or Adam's), and ``load_state_dict``, first checks each parameter's gradient, ``exp_avg``,
``exp_avg_sq`` and ``step`` against the parameter (``check_state``: four lists of shapes compared, about
10 µs of a 0.6 ms step at 9 tensors on the loaded 2-core host).
"""
from __future__ import annotations

from collections.abc import Iterable

import torch

from qtopt_torchrl.errors import ConfigError


class ClippedAdam(torch.optim.Adam):
    """``torch.optim.Adam`` whose ``step`` first clips the global gradient norm to ``max_grad_norm``.

    Args:
        params: the parameters (one group).
        lr: learning rate.
        max_grad_norm: the clip (``None``: no clipping).
        fused: torch's fused kernel (CPU, CUDA); needed for the direct step.
    """

    def __init__(self, params: Iterable[torch.Tensor], lr: float, max_grad_norm: float | None = None, fused: bool = False):
        super().__init__(params, lr=lr, fused=fused)
        if max_grad_norm is not None and not max_grad_norm > 0:
            raise ValueError(f"optim.max_grad_norm must be > 0 or null, got {max_grad_norm}")
        self.max_grad_norm = max_grad_norm

    def __getstate__(self) -> dict:  # (Optimizer's keeps only its own three keys: a deepcopy would lose the clip)
        return {**super().__getstate__(), "max_grad_norm": self.max_grad_norm}

    def _direct(self, grads_given: bool = False) -> bool:
        """Whether the step may call the fused kernel itself (see the module's docstring); ``grads_given``:
        for gradients passed in (``step_with``) rather than in ``.grad``."""
        if len(self.param_groups) != 1:
            return False
        group = self.param_groups[0]
        if not group["fused"] or group["amsgrad"] or group["capturable"] or group["differentiable"]:
            return False
        if group.get("decoupled_weight_decay", False) or isinstance(group["lr"], torch.Tensor):
            return False
        return all((grads_given or p.grad is not None) and "step" in self.state[p] for p in group["params"])

    def load_state_dict(self, state_dict: dict) -> None:
        """As ``Optimizer.load_state_dict``, then ``check_state``: a state of another critic's shapes is
        refused here, the optimizer keeping the state it had, rather than written past by the fused kernel
        at the next step."""
        # (torch's load replaces both containers, so the old ones are the state before it)
        state, param_groups = self.state, self.param_groups
        super().load_state_dict(state_dict)
        try:
            self.check_state()
        except ValueError:
            self.state, self.param_groups = state, param_groups
            raise

    def check_state(self, grads: list[torch.Tensor] | None = None) -> None:
        """Raise an error naming the first parameter whose gradient (``ValueError``) or Adam state
        (``ConfigError``: a checkpoint of another critic) does not match it.

        Args:
            grads: the gradients of the one group's parameters, in order (``step_with``); ``None``: each
                parameter's ``.grad``.
        """
        for g, group in enumerate(self.param_groups):
            names = group.get("param_names")
            given = grads if grads is not None and g == 0 else [p.grad for p in group["params"]]
            for i, (p, grad) in enumerate(zip(group["params"], given)):
                state = self.state.get(p)
                bad = None
                if grad is not None and grad.shape != p.shape:
                    bad = f"its gradient has shape {tuple(grad.shape)}"
                elif state:
                    for key in ("exp_avg", "exp_avg_sq"):
                        if key in state and state[key].shape != p.shape:
                            bad = f"its optimizer state {key} has shape {tuple(state[key].shape)}"
                            break
                    else:
                        if "step" in state and torch.is_tensor(state["step"]) and state["step"].dim() != 0:
                            bad = f"its optimizer state step has shape {tuple(state['step'].shape)}, not a scalar"
                if bad is not None:
                    name = names[i] if names else f"{i} of group {g}"
                    where = f"optimizer parameter {name} of shape {tuple(p.shape)}: {bad}"
                    if bad.startswith("its gradient"):  # (a bug of the caller's gradient code)
                        raise ValueError(f"{where}; step_with takes one gradient per parameter, of its shape")
                    # a checkpoint's state: ConfigError, which the command line prints as one line
                    raise ConfigError(
                        f"{where}; the optimizer state is of another critic (resume a checkpoint with the "
                        "config it was written with)"
                    )

    def zero_grad(self, set_to_none: bool = True) -> None:
        """As ``Optimizer.zero_grad``, without its profiler scope and per-device grouping when the grads
        are only dropped (``set_to_none``, the trainer's way)."""
        if not set_to_none:
            return super().zero_grad(set_to_none)
        for group in self.param_groups:
            for p in group["params"]:
                p.grad = None

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:  # (the gradients come from the closure: clip after it has run)
            with torch.enable_grad():
                loss = closure()
        if not self._direct():
            self.check_state()
            if self.max_grad_norm is not None:
                params = [p for group in self.param_groups for p in group["params"] if p.grad is not None]
                torch.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
            # torch wraps each optimizer class's step, once, in a caller of the step hooks; this class's
            # wrapper has run them, so Adam's is called without its own
            adam_step = torch.optim.Adam.step
            adam_step = adam_step.__wrapped__ if getattr(adam_step, "hooked", False) else adam_step
            adam_step(self)
            return loss
        group = self.param_groups[0]
        self._fused_step(group, [p.grad for p in group["params"]])
        return loss

    @torch.no_grad()
    def step_with(self, grads: list[torch.Tensor]) -> None:
        """``step`` with the gradients given (in the parameters' order) rather than read from ``.grad``: a
        gradient step computed without autograd (``fast.update``)."""
        if not (len(self.param_groups) == 1 and len(grads) == len(self.param_groups[0]["params"])):
            raise ValueError("step_with takes one gradient per parameter of the optimizer's one group")
        group = self.param_groups[0]
        if self._direct(grads_given=True):
            self._fused_step(group, grads)
            return
        for p, grad in zip(group["params"], grads):  # (Adam's state is made at the first step, from .grad)
            p.grad = grad
        self.step()
        for p in group["params"]:
            p.grad = None

    def _fused_step(self, group: dict, grads: list[torch.Tensor]) -> None:
        params = group["params"]
        states = [self.state[p] for p in params]
        scale = None
        if self.max_grad_norm is not None:
            norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
            scale = norm.add_(1e-6).div_(self.max_grad_norm).clamp_(min=1.0)
        steps, exp_avgs, exp_avg_sqs = [s["step"] for s in states], [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states]
        # the kernel checks no shapes (see the module's docstring): compare them all, list against list
        shapes = [p.shape for p in params]
        if not (
            [g.shape for g in grads] == shapes and [t.shape for t in exp_avgs] == shapes
            and [t.shape for t in exp_avg_sqs] == shapes and all(not t.shape for t in steps)
        ):
            self.check_state(grads)  # (names the parameter)
            raise ValueError("optimizer step: the gradients, Adam's state and the parameters differ in shape")
        torch._foreach_add_(steps, 1)
        beta1, beta2 = group["betas"]
        torch._fused_adam_(
            params, grads, exp_avgs, exp_avg_sqs, [], steps,
            amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"],
            eps=group["eps"], maximize=group["maximize"], grad_scale=scale, found_inf=None,
        )
