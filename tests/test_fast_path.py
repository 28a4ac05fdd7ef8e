"""Guards of the fast CEM path (bf16 scoring: the fused AMX kernel, oneDNN's fused layers; torch.compile)
against fp32. The guards that matter run on both CPU bf16 scorers (``cpu_scorer``).

On the same candidates, bf16 scores pick the fp32 argmax (or one within ``TOL`` of the Q spread) on at
least 98% of states. Over a whole CEM run the two paths part ways: where two candidates are within
bf16's resolution the elites differ, and so do the next iteration's samples, so the final actions are
the same (within 1e-3) on only 40-80% of states of a random critic. The guard there is the value of
the choice: bf16 must lose less than the CEM's own sampling noise (fp32, another seed) does.
"""
import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torch.nn import functional as F

from qtopt_torchrl.modules import CEMConfig, IQNCritic, MLPCritic, QRCritic, cem_maximize
from qtopt_torchrl.fast import Backend
from qtopt_torchrl.fast import kernel as fused
from qtopt_torchrl.fast import scorers as scorer_module
from qtopt_torchrl.objectives import PolyakLagUpdate, QTOptLoss

TOL = 0.01  # of the per-state Q spread over 64 uniform candidate actions
STATES, OBS, ACT = 1000, 9, 2  # Reacher sizes, paper-sized critics
LOW, HIGH = -torch.ones(ACT), torch.ones(ACT)

needs_bf16 = pytest.mark.skipif(
    Backend.choose("auto", "cpu").dtype is None, reason="this CPU has no native bf16 (AMX / AVX512-BF16)"
)
FP32 = Backend.choose("fp32", "cpu")


@pytest.fixture(params=["fused", "onednn"])
def cpu_scorer(request):
    """The backend of the bf16 CPU scorer under test: the fused AMX kernel (the default where it runs) or oneDNN's
    calls (``precision.fused=false``, and the default on AVX512-BF16 CPUs without AMX)."""
    if request.param == "fused" and fused._library() is None:
        pytest.skip("the fused AMX kernel does not run here")
    backend = Backend.choose("bf16", "cpu", fused=request.param == "fused")
    assert backend.scoring == request.param
    return backend


CRITICS = {
    "mlp": lambda: MLPCritic(OBS, ACT, [256, 256]),
    "qr": lambda: QRCritic(OBS, ACT, [256, 256]),
    "iqn": lambda: IQNCritic(OBS, ACT, [256, 256]),
    "iqn-first": lambda: IQNCritic(OBS, ACT, [256, 256], num_scoring_taus=8, embedding_layer="first"),
}


def _critic(name: str, seed: int = 0):
    torch.manual_seed(seed)
    critic = CRITICS[name]()
    with torch.no_grad():  # a trained critic's scale: Q of order 10, clearly action-dependent
        critic.action_layer.weight.mul_(5)
        critic.head.weight.mul_(20)
    return critic


def _cem(critic, obs, backend, seed):
    """The CEM's choices from the draws of ``seed``, the same whichever scorer (the fused kernel would draw
    its own: ``test_fused_kernel.py`` tests those)."""
    torch.manual_seed(seed)
    config = CEMConfig()
    noise = torch.randn(config.num_iterations, obs.shape[0], config.num_samples, ACT)
    action, _ = cem_maximize(backend.scorer(critic, obs), LOW, HIGH, obs.shape[0], config, noise)
    return action


def _torch_draws_in_the_kernel(monkeypatch):
    """The fused kernel's CEM draws what the torch loop draws (``torch.randn`` of every round) instead of its
    own normals, so that bf16 is all that parts it from the fp32 path."""
    maximize = fused.FusedScorer.maximize

    def with_torch_draws(self, low, high, elites, init_std, std_floor, noise, iterations=2, samples=64):
        if noise is None:
            noise = torch.randn(iterations, self.states.shape[0], samples, low.shape[-1])
        return maximize(self, low, high, elites, init_std, std_floor, noise, iterations, samples)

    monkeypatch.setattr(fused.FusedScorer, "maximize", with_torch_draws)


@torch.no_grad()
def _value_gaps(critic, backend, seed_a=100, seed_b=100):
    """Per state: fp32 Q of the fp32 CEM's choice (seed_a) minus fp32 Q of the ``backend``'s CEM's choice
    (seed_b)."""
    obs = torch.randn(STATES, OBS)
    rescore = FP32.scorer(critic, obs)
    reference = rescore(_cem(critic, obs, FP32, seed_a).unsqueeze(1)).squeeze(1)
    other = rescore(_cem(critic, obs, backend, seed_b).unsqueeze(1)).squeeze(1)
    return reference - other


@needs_bf16
@pytest.mark.parametrize("name", list(CRITICS))
def test_bf16_picks_the_fp32_best_candidate_on_98_percent_of_states(name, cpu_scorer):
    """Scoring the same 64 candidates per state, the bf16 argmax is the fp32 argmax, or within TOL of
    the state's Q spread of it (measured: 99.9-100% within TOL, 97-99% the very same candidate)."""
    critic = _critic(name)
    obs, candidates = torch.randn(STATES, OBS), torch.rand(STATES, 64, ACT) * 2 - 1
    with torch.no_grad():
        low, exact = cpu_scorer.scorer(critic, obs)(candidates), FP32.scorer(critic, obs)(candidates)
    best = exact.max(1).values
    gap = best - exact.gather(1, low.argmax(1, keepdim=True)).squeeze(1)
    spread = best - exact.min(1).values
    share = (gap <= TOL * spread).float().mean().item()
    assert share >= 0.98, f"{name}: bf16 argmax within {TOL:.0%} of the spread on only {share:.1%} of states"
    assert (low.argmax(1) == exact.argmax(1)).float().mean() >= 0.95


@needs_bf16
@pytest.mark.parametrize("name", ["mlp", "iqn"])
def test_bf16_moves_the_cem_choice_less_than_its_own_sampling_noise(name):
    """Over the whole CEM the trajectories part (other elites, then other samples), but the value lost
    to bf16 is smaller than what another seed of the fp32 CEM loses (measured: 3-10x smaller)."""
    critic = _critic(name)
    bf16_gap = _value_gaps(critic, Backend.choose("bf16", "cpu")).abs().mean()
    seed_gap = _value_gaps(critic, FP32, seed_b=101).abs().mean()
    assert bf16_gap < 0.5 * seed_gap


@needs_bf16
@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled"])
def test_bf16_targets_agree_with_fp32_targets(compiled, cpu_scorer, monkeypatch):
    """The loss's targets: the chosen action is re-scored in fp32 by both target critics, so bf16
    only enters through a*; from the same draws, y agrees within TOL * gamma * spread on >= 98% of
    transitions. With ``precision.compile`` the CEM and theta1's re-score are one compiled graph
    (``compiled_target_cem``), which draws the eager CEM's random numbers."""
    monkeypatch.setattr(scorer_module, "_COMPILED_CEM", {})  # what gets compiled below is this test's doing
    _torch_draws_in_the_kernel(monkeypatch)
    critic = _critic("mlp")
    targets, batch, rng_after, compile_held = {}, _transitions(), {}, False
    backends = {"fp32": Backend.choose("fp32", "cpu", fused=cpu_scorer.fused),
                "bf16": dataclasses.replace(cpu_scorer, compile=compiled)}
    for precision, backend in backends.items():
        loss = QTOptLoss(critic, LOW, HIGH, gamma=0.9, cem=CEMConfig(), precision=precision, backend=backend)
        PolyakLagUpdate(loss, tau=0.005, lag=100)  # theta1 = theta2 = theta at construction
        torch.manual_seed(7)
        targets[precision] = loss.compute_target(batch)
        if precision == "bf16":
            compile_held = backend.compiling  # (a failed compile switches it off)
        rng_after[precision] = torch.get_rng_state()
    if compiled and cpu_scorer.scoring == "fused":  # (the kernel runs the whole CEM: nothing is compiled)
        assert "fn" not in scorer_module._COMPILED_CEM
    elif compiled:
        if not compile_held:  # compiling failed and the targets were computed eagerly
            pytest.skip("torch.compile is unavailable here (no C++ compiler?)")
        # Built by this test's call, which then returned without failing: the targets are the graph's.
        assert "fn" in scorer_module._COMPILED_CEM
        assert torch.equal(rng_after["fp32"], rng_after["bf16"])  # as many draws as the eager CEM's
    with torch.no_grad():
        q = FP32.scorer(critic, batch["next", "observation"])(torch.rand(STATES, 64, ACT) * 2 - 1)
    spread = q.max(1).values - q.min(1).values
    diff = (targets["fp32"] - targets["bf16"]).abs()
    assert (diff <= TOL * 0.9 * spread).float().mean() >= 0.98
    assert diff.mean() < 1e-3 * targets["fp32"].abs().mean()


def _transitions() -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(STATES, OBS),
            "action": torch.rand(STATES, ACT) * 2 - 1,
            "next": {
                "observation": torch.randn(STATES, OBS),
                "reward": torch.randn(STATES, 1),
                "terminated": torch.zeros(STATES, 1, dtype=torch.bool),
            },
        },
        [STATES],
    )


def _plain_bf16_scores(critic, obs, actions, head_weight, head_bias):
    """The reference bf16 pass: bf16-rounded weights and inputs, F.linear and ReLU layer by layer."""
    bf16 = torch.bfloat16
    x = F.linear(actions.to(bf16), critic.action_layer.weight.to(bf16)) + critic.embed_state(obs).unsqueeze(1).to(bf16)
    x = torch.relu(x)
    for layer in critic.torso:
        if isinstance(layer, torch.nn.Linear):
            x = torch.relu(F.linear(x, layer.weight.to(bf16), layer.bias.to(bf16)))
    return F.linear(x.float(), head_weight, head_bias).squeeze(-1)


@needs_bf16
def test_cpu_bf16_scorer_is_as_close_to_fp32_as_the_plain_bf16_pass(cpu_scorer):
    """The CPU scorer (the kernel; oneDNN's fused layers over ``[s, a]`` with the head's offset and hi + lo
    weights) is about as close to fp32 as the plain bf16 layers with an fp32 head are (mean error within
    1.1x)."""
    critic = _critic("mlp")
    obs, actions = torch.randn(32, OBS), torch.rand(32, 16, ACT) * 2 - 1
    with torch.no_grad():
        fast = cpu_scorer.scorer(critic, obs)(actions)
        plain = _plain_bf16_scores(critic, obs, actions, critic.head.weight, critic.head.bias)
        exact = FP32.scorer(critic, obs)(actions)
    assert torch.allclose(exact, critic(obs, actions).squeeze(-1), atol=1e-4)
    assert (fast - exact).abs().mean() <= 1.1 * (plain - exact).abs().mean()
    assert (fast - exact).abs().max() < 0.02 * exact.abs().max()


def test_compiled_scoring_equals_eager_scoring():
    """``precision.compile`` fuses the element-wise stages of the generic scorer (the kernel and the oneDNN
    scorer have none, so the backend here scores on the generic one); the scores are the eager ones."""
    generic = dataclasses.replace(Backend.choose("auto", "cpu", fused=False), scoring="generic")
    critic = _critic("mlp")
    obs, actions = torch.randn(8, OBS), torch.rand(8, 16, ACT) * 2 - 1
    dtype = generic.dtype
    with torch.no_grad():
        eager = generic.scorer(critic, obs)(actions)
        compiling = dataclasses.replace(generic, compile=True)
        compiled = compiling.scorer(critic, obs)(actions)
        if not compiling.compiling:  # the stages fell back to eager: nothing compared
            pytest.skip("torch.compile is unavailable here (no C++ compiler?)")
        assert {"first", "head"} <= set(scorer_module._COMPILED)  # the scorer was built on compiled stages
    tol = 1e-5 if dtype is None else 0.02 * eager.abs().max().item()
    assert torch.allclose(compiled, eager, atol=tol)


def test_scoring_leaves_the_global_rng_alone():
    """Seeded evaluation relies on the CEM being the only consumer of the RNG: the first scoring call of
    a process (which probes oneDNN) must not draw from it."""
    critic = _critic("mlp")
    obs, actions = torch.randn(4, OBS), torch.rand(4, 8, ACT) * 2 - 1
    scorer_module._onednn_works.cache_clear()
    state = torch.get_rng_state()
    with torch.no_grad():
        Backend.choose("bf16", "cpu").scorer(critic, obs)(actions)
    assert torch.equal(torch.get_rng_state(), state)


@needs_bf16
def test_bf16_scores_keep_their_resolution_when_q_is_large(cpu_scorer):
    """At Q ~ 1000 bf16 steps are 4 apart, 40% of a state's spread of ~10: a head that rounds Q itself
    often picks the wrong candidate, the scorers (the kernel's head is fp32; oneDNN's rounds only Q minus
    a per-state reference) still pick the fp32 best within TOL of the spread on >= 98% of states."""
    critic = _critic("mlp")
    with torch.no_grad():
        critic.head.bias.fill_(1000.0)
    obs, candidates = torch.randn(STATES, OBS), torch.rand(STATES, 64, ACT) * 2 - 1
    with torch.no_grad():
        low, exact = cpu_scorer.scorer(critic, obs)(candidates), FP32.scorer(critic, obs)(candidates)
    best, spread = exact.max(1).values, exact.max(1).values - exact.min(1).values
    assert 4.0 > 10 * TOL * spread.median()  # the premise: bf16's step at 1000 dwarfs the tolerance

    def share_within_tol(scores):
        gap = best - exact.gather(1, scores.argmax(1, keepdim=True)).squeeze(1)
        return (gap <= TOL * spread).float().mean().item()

    assert share_within_tol(low) >= 0.98
    assert share_within_tol(exact.bfloat16().float()) < 0.9  # rounding Q itself fails this guard


_FAULTS_SCRIPT = """
import resource, torch
from qtopt_torchrl.allocator import keep_freed_memory
if not keep_freed_memory():
    print("no-glibc"); raise SystemExit
from qtopt_torchrl.fast import Backend
from qtopt_torchrl.modules import CEMConfig, MLPCritic
from qtopt_torchrl.objectives import PolyakLagUpdate, QTOptLoss
from tensordict import TensorDict
# (precision.fused=false: oneDNN's layer-at-a-time calls, 8 MB of activations per layer; the kernel keeps none)
loss = QTOptLoss(MLPCritic(9, 2, [256, 256]), -torch.ones(2), torch.ones(2), cem=CEMConfig(), precision="auto",
                 backend=Backend.choose("auto", "cpu", fused=False))
PolyakLagUpdate(loss, tau=0.005, lag=100)
batch = TensorDict({"next": {"observation": torch.randn(256, 9), "reward": torch.randn(256, 1),
                             "terminated": torch.zeros(256, 1, dtype=torch.bool)}}, [256])
for _ in range(3):
    loss.compute_target(batch)
windows = []
for _ in range(3):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        loss.compute_target(batch)
    windows.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 5)
print(min(windows))
"""


def test_bellman_targets_reuse_freed_memory():
    """With ``keep_freed_memory`` (the trainer calls it first), a CEM iteration's activations (oneDNN's
    scorer, the generic one) come from memory freed before, not from fresh pages (measured without it: 3,700 to 8,100 page faults per target
    batch, in every window). Measured in a fresh process, as a run is (what earlier tests left in this
    one's heap varies), in three windows of 5 batches: the best one, since an unrelated burst of faults
    (about 400 per batch, one window in ten) hits one window, not all of them."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _FAULTS_SCRIPT], capture_output=True, text=True, check=True).stdout
    if "no-glibc" in out:
        pytest.skip("not glibc: its allocator is left alone")
    faults = float(out.split()[-1])
    assert faults < 200, f"{faults:.0f} page faults per Bellman target batch"


@pytest.mark.parametrize("noisy", [None, 0.5], ids=["plain", "noisy"])
def test_an_iqn_critics_hidden_features_on_plain_tensors_are_its_modules(noisy):
    """``fast.quantile._hidden`` (the IQN torso on ``plain_features``, in the loss and the targets) gives
    ``IQNCritic.hidden``'s features and the same gradients of every torso parameter; the CEM's ``[B, S, A]`` layout
    keeps the modules."""
    from qtopt_torchrl.fast.quantile import _hidden

    torch.manual_seed(4)
    critic = IQNCritic(9, 2, [32, 24], noisy_sigma=noisy)
    obs, act = torch.randn(16, 9), torch.rand(16, 2) * 2 - 1
    weights = torch.randn(16, 24)
    results = []
    for hidden in (_hidden, lambda c, o, a: c.hidden(o, a)):
        critic.zero_grad()
        h = hidden(critic, obs, act)
        (h * weights).sum().backward()
        results.append([h.detach(), *(p.grad.clone() for p in (critic.state_layer.weight, critic.state_layer.bias,
                                                               critic.action_layer.weight, critic.torso[1].weight))])
    for got, want in zip(*results):
        assert torch.allclose(got, want, rtol=1e-5, atol=1e-6)
    sampled = act.unsqueeze(1).expand(-1, 3, -1)
    assert torch.equal(_hidden(critic, obs, sampled), critic.hidden(obs, sampled))
