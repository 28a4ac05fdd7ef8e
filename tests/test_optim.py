"""``ClippedAdam`` (``objectives/optim.py``): its direct step is ``clip_grad_norm_`` then torch's Adam."""
import copy

import pytest
import torch

from qtopt_torchrl.modules import MLPCritic
from qtopt_torchrl.objectives import ClippedAdam


def _train(critic, optimizer, steps, clip_reference=None, seed=0):
    """``steps`` gradient steps on a fixed regression; with ``clip_reference``, clip as the trainer did
    before ``ClippedAdam`` (``clip_grad_norm_``, then ``step``)."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        obs, act = torch.randn(64, 9, generator=g), torch.rand(64, 2, generator=g) * 2 - 1
        target = torch.randn(64, 1, generator=g) * 30  # large errors: the clip binds
        loss = torch.nn.functional.huber_loss(critic(obs, act), target)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if clip_reference is not None:
            torch.nn.utils.clip_grad_norm_(critic.parameters(), clip_reference)
        optimizer.step()


@pytest.mark.parametrize("max_grad_norm", [0.5, 1e6, None])  # binding, never binding, no clip
def test_the_direct_step_is_clip_grad_norm_then_adam(max_grad_norm):
    torch.manual_seed(0)
    critic = MLPCritic(9, 2, [64, 64])
    reference, start = copy.deepcopy(critic), copy.deepcopy(critic)
    ours = ClippedAdam(critic.parameters(), lr=1e-3, max_grad_norm=max_grad_norm, fused=True)
    theirs = torch.optim.Adam(reference.parameters(), lr=1e-3, fused=True)
    _train(critic, ours, 20)
    _train(reference, theirs, 20, clip_reference=max_grad_norm)
    assert ours._direct()  # (the steps after the first took the direct path)
    assert max((p - p0).abs().max() for p, p0 in zip(critic.parameters(), start.parameters())) > 1e-3
    for p, q in zip(critic.parameters(), reference.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    for p, q in zip(critic.parameters(), reference.parameters()):
        torch.testing.assert_close(ours.state[p]["exp_avg_sq"], theirs.state[q]["exp_avg_sq"], rtol=1e-4, atol=1e-9)


def test_step_hooks_run_once_a_step_and_a_second_group_takes_adams_own_step():
    """Step hooks run once per step on the direct path; where the direct call does not apply (here a
    second parameter group) the step is ``clip_grad_norm_`` and ``Adam.step``, with the same result."""
    torch.manual_seed(0)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # (torch wraps Adam.step at its first instance)
    for groups in (1, 2):
        critic = MLPCritic(9, 2, [32])
        reference = copy.deepcopy(critic)
        params = list(critic.parameters())
        ours = ClippedAdam(params[: len(params) // groups], lr=1e-3, max_grad_norm=0.5, fused=True)
        if groups == 2:
            ours.add_param_group({"params": params[len(params) // 2:]})
        calls = []
        ours.register_step_post_hook(lambda *_: calls.append(1))
        _train(critic, ours, 5)
        _train(reference, torch.optim.Adam(reference.parameters(), lr=1e-3, fused=True), 5, clip_reference=0.5)
        assert len(calls) == 5 and ours._direct() == (groups == 1)
        for p, q in zip(critic.parameters(), reference.parameters()):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_a_closure_is_run_before_the_clip():
    """With a closure (the gradients are computed inside it) the step clips what the closure computed, and
    returns its loss."""
    torch.manual_seed(0)
    critic = MLPCritic(9, 2, [32])
    reference = copy.deepcopy(critic)
    obs, act, target = torch.randn(64, 9), torch.rand(64, 2), torch.randn(64, 1) * 30
    ours = ClippedAdam(critic.parameters(), lr=1e-3, max_grad_norm=0.5, fused=True)
    theirs = torch.optim.Adam(reference.parameters(), lr=1e-3, fused=True)
    for _ in range(3):
        def closure(net=critic, optimizer=ours):
            optimizer.zero_grad()
            value = torch.nn.functional.huber_loss(net(obs, act), target)
            value.backward()
            return value
        returned = ours.step(closure)
        theirs.zero_grad()
        torch.nn.functional.huber_loss(reference(obs, act), target).backward()
        torch.nn.utils.clip_grad_norm_(reference.parameters(), 0.5)
        theirs.step()
        assert returned is not None and returned.ndim == 0
    for p, q in zip(critic.parameters(), reference.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_its_state_round_trips_a_checkpoint():
    """A resumed run's optimizer goes on where it stopped: the state dict is Adam's."""
    torch.manual_seed(0)
    critic = MLPCritic(9, 2, [32])
    optimizer = ClippedAdam(critic.parameters(), lr=1e-3, max_grad_norm=0.5, fused=True)
    _train(critic, optimizer, 3)
    resumed_critic = copy.deepcopy(critic)
    resumed = ClippedAdam(resumed_critic.parameters(), lr=1e-3, max_grad_norm=0.5, fused=True)
    resumed.load_state_dict(copy.deepcopy(optimizer.state_dict()))
    _train(critic, optimizer, 3, seed=1)
    _train(resumed_critic, resumed, 3, seed=1)
    for p, q in zip(critic.parameters(), resumed_critic.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_a_bad_clip_is_refused():
    with pytest.raises(ValueError, match="max_grad_norm"):
        ClippedAdam(MLPCritic(3, 1, [8]).parameters(), lr=1e-3, max_grad_norm=0.0)


_OTHER_AGENTS_STATE = r"""
import copy, sys
import torch
from qtopt_torchrl.modules import MLPCritic
from qtopt_torchrl.objectives import ClippedAdam

def trained(hidden, steps=2):
    torch.manual_seed(0)
    critic = MLPCritic(9, 2, hidden)
    optimizer = ClippedAdam(critic.parameters(), lr=1e-3, max_grad_norm=0.5, fused=True)
    for _ in range(steps):
        optimizer.zero_grad()
        critic(torch.randn(8, 9), torch.rand(8, 2)).sum().backward()
        optimizer.step()
    return critic, optimizer

def report(case, run):
    try:
        run()
    except ValueError as error:  # (ConfigError for a state: the command line prints it as one line)
        print(case, "|", type(error).__name__, "|", error, flush=True)
    else:
        print(case, "| no error", flush=True)

_, other = trained([64, 64])
critic, optimizer = trained([128, 128])
report("load", lambda: optimizer.load_state_dict(copy.deepcopy(other.state_dict())))
p0 = optimizer.param_groups[0]["params"][0]
print("kept |", tuple(optimizer.state[p0]["exp_avg"].shape), flush=True)
def tampered():  # (a state written past load_state_dict: the step itself checks)
    optimizer.state[p0]["exp_avg_sq"] = torch.zeros(3, 9)
    critic(torch.randn(8, 9), torch.rand(8, 2)).sum().backward()
    optimizer.step()
report("step", tampered)
critic, optimizer = trained([128, 128])
grads = [torch.zeros_like(p) for p in optimizer.param_groups[0]["params"]]
grads[2] = torch.zeros(5)
report("step_with", lambda: optimizer.step_with(grads))
"""


def test_a_state_of_another_critic_is_refused_with_one_line_naming_the_parameter():
    """The resume crash (``free(): invalid size``): Adam's state of a [64, 64] critic loaded into the optimizer
    of a [128, 128] one. torch's fused kernel (``Adam(fused=True)``'s own step too) writes past the state's
    tensors; ``ClippedAdam`` refuses it at the load, at a step and for ``step_with``'s gradients, naming the
    parameter. In a child process: without the check the kernel crashes the interpreter."""
    import os
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", _OTHER_AGENTS_STATE], capture_output=True, text=True, timeout=300,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, f"the child died ({result.returncode}): {result.stderr[-2000:]}"
    lines = {case: rest for case, rest in (line.split(" | ", 1) for line in result.stdout.splitlines())}
    kinds = {case: rest.split(" | ", 1)[0] for case, rest in lines.items() if case != "kept"}
    assert kinds == {"load": "ConfigError", "step": "ConfigError", "step_with": "ValueError"}
    lines = {case: rest.split(" | ", 1)[-1] for case, rest in lines.items()}
    assert lines["load"].startswith("optimizer parameter 0 of group 0 of shape (128, 9): its optimizer state exp_avg has shape (64, 9)")
    assert lines["kept"] == "(128, 9)"  # (the refused load left the optimizer's own state)
    assert lines["step"].startswith("optimizer parameter 0 of group 0 of shape (128, 9): its optimizer state exp_avg_sq has shape (3, 9)")
    assert lines["step_with"].startswith("optimizer parameter 2 of group 0 of shape (128, 2): its gradient has shape (5,)")
    assert all("config it was written with" in lines[case] for case in ("load", "step"))
    assert lines["step_with"].endswith("step_with takes one gradient per parameter, of its shape")
