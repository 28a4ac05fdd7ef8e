"""The fused AMX scoring kernel (``fast/kernel.py``, ``fast/fused_mlp.c``): its arithmetic, its build and its
fallback. The CEM-level guards against fp32 (98% of choices, the targets) are in ``test_fast_path.py`` and
run on it there, since it is the default bf16 CPU scorer."""
import os
import shutil
import warnings

import pytest
import torch

from qtopt_torchrl.modules import CEMConfig, MLPCritic, cem_maximize
from qtopt_torchrl.fast import Backend
from qtopt_torchrl.fast import kernel as fused
from qtopt_torchrl.fast.scorers import kernel_fits

needs_kernel = pytest.mark.skipif(fused._library() is None, reason="the fused AMX kernel does not run here (no AMX-BF16 CPU)")
BF16 = torch.bfloat16
KERNEL = Backend.choose("bf16", "cpu")  # the kernel's scoring where it runs (precision.fused, the default)


def _layers(widths, seed):
    g = torch.Generator().manual_seed(seed)
    weights = [torch.randn(n, k, generator=g) / k**0.5 for k, n in zip(widths[:-1], widths[1:])]
    biases = [torch.randn(n, generator=g) * 0.1 for n in widths[1:]]
    head = torch.randn(widths[-1], generator=g) / widths[-1] ** 0.5
    return weights, biases, head, torch.tensor(0.3)


def _reference(states, actions, weights, biases, head, head_bias, emulate_bf16, vector_first=False):
    """The MLP in fp32; with ``emulate_bf16``, rounding what the kernel rounds: the ``[s, a]`` input and the
    first weight (unless ``vector_first``: the kernel's fp32 first layer), the other weights and the hidden
    activations between layers (biases, the last layer's outputs and the head stay fp32)."""
    x = torch.cat([states.unsqueeze(1).expand(-1, actions.shape[1], -1), actions], -1)
    round_ = (lambda t: t.to(BF16).float()) if emulate_bf16 else (lambda t: t)
    x = x if vector_first else round_(x)
    for i, (w, b) in enumerate(zip(weights, biases)):
        x = torch.relu(x @ (w if i == 0 and vector_first else round_(w)).T + b)
        if i + 1 < len(weights):
            x = round_(x)
    return x @ head + head_bias


def test_the_kernel_builds_where_the_cpu_has_amx():
    """A machine with AMX-BF16 and a C compiler gets the kernel: its build failing quietly would leave
    every run on the 1.4x slower oneDNN scorer."""
    if not fused._cpu_has_amx():
        pytest.skip("this CPU has no AMX-BF16")
    assert fused._library() is not None


@needs_kernel
@pytest.mark.parametrize(
    "obs_dim, act_dim, hidden, batch, samples, vector",
    [
        (9, 2, [256, 256], 256, 64, True),  # Reacher at paper settings
        (9, 2, [256, 256], 256, 64, False),  # the same on the tile products' first layer
        (26, 6, [256, 256], 7, 13, False),  # HalfCheetah; 91 rows: a partial last block, blocks across states
        (26, 4, [256, 256], 7, 13, True),  # the widest vector action, blocks across states
        (60, 3, [100, 50, 70], 5, 31, True),  # three hidden layers none of them aligned
        (60, 8, [100, 50, 70], 5, 31, False),  # a 96-wide input (three chunks)
        (190, 10, [256, 256], 9, 40, False),  # 224 wide: past oneDNN's concatenated path, seven K steps
        (3, 1, [32], 3, 3, False),  # one hidden layer: the first is the last
    ],
)
def test_kernel_scores_are_the_bf16_pass_it_implements(obs_dim, act_dim, hidden, batch, samples, vector):
    """Against the same pass written in torch with the same roundings, the kernel differs by accumulation
    order only (measured: 1e-7 to 3e-4 of the scores' scale), far less than bf16's own error against fp32
    (3e-3 to 8e-3); padding rows, inputs and units changes nothing. Both first layers: the fp32 vector one
    (``vector_first_layer``: the scorer's choice for actions up to 4 wide and two layers or more) and tile
    products over the bf16 ``[s, a]`` rows. On the vector path the first layer's fp32 sums run in another
    order than torch's, so an output on a bf16 rounding boundary can round the other way: 2.0e-3 of the
    scale at most (60 state dimensions), in one score of 155; the mean stays at accumulation order's."""
    weights, biases, head, head_bias = _layers([obs_dim + act_dim, *hidden], seed=obs_dim)
    g = torch.Generator().manual_seed(1)
    states, actions = torch.randn(batch, obs_dim, generator=g), torch.rand(batch, samples, act_dim, generator=g) * 2 - 1
    scorer = fused.FusedScorer(states, weights, biases, head, head_bias)
    assert (scorer.kernel[2] is not None) == fused.vector_first_layer(act_dim, len(hidden))
    scorer.kernel = fused._kernel_inputs(scorer.lib, weights, biases, head, head_bias, vector)
    got = scorer(actions)
    emulated = _reference(states, actions, weights, biases, head, head_bias, emulate_bf16=True, vector_first=vector)
    exact = _reference(states, actions, weights, biases, head, head_bias, emulate_bf16=False)
    assert got.shape == (batch, samples) and got.dtype == torch.float32
    scale = exact.abs().max()
    assert (got - emulated).abs().max() <= (3e-3 if vector else 1e-3) * scale
    assert (got - exact).abs().max() <= 0.02 * scale
    assert (got - emulated).abs().mean() < 0.1 * (got - exact).abs().mean()


@needs_kernel
def test_the_critics_scorer_is_the_kernel_and_the_switch_turns_it_off():
    """``precision.fused`` decides between the kernel and oneDNN's calls: both score the critic within
    bf16's error, and differently (they round different things)."""
    torch.manual_seed(0)
    critic = MLPCritic(9, 2, [256, 256])
    obs, actions = torch.randn(16, 9), torch.rand(16, 8, 2) * 2 - 1
    off = Backend.choose("bf16", "cpu", fused=False)
    assert (KERNEL.scoring, KERNEL.fused, off.scoring, off.fused) == ("fused", True, "onednn", False)
    with torch.no_grad():
        exact = critic(obs, actions).squeeze(-1)
        assert kernel_fits(critic)
        assert isinstance(KERNEL.scorer(critic, obs), fused.FusedScorer)
        kernel = KERNEL.scorer(critic, obs)(actions)
        assert not isinstance(off.scorer(critic, obs), fused.FusedScorer)
        onednn = off.scorer(critic, obs)(actions)
    for scores in (kernel, onednn):
        assert (scores - exact).abs().max() < 0.02 * exact.abs().max()
    assert not torch.equal(kernel, onednn)


def test_a_failed_build_says_so_once_and_the_cem_scores_with_onednn(monkeypatch, tmp_path):
    """A compiler that fails: one warning that names the fallback, no exception, the critic still scores."""
    if not fused._cpu_has_amx():
        pytest.skip("this CPU has no AMX-BF16: the kernel is never built")
    monkeypatch.setenv("CC", "false")  # a "compiler" that exits 1
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # no cached build to fall back on
    fused._library.cache_clear()
    try:
        with pytest.warns(UserWarning, match="building the fused AMX scorer failed.*oneDNN"):
            assert fused._library() is None
        critic = MLPCritic(9, 2, [64, 64])
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # said once: the scorer does not warn again
            assert not kernel_fits(critic)
            backend = Backend.choose("bf16", "cpu")
            assert backend.scoring == "onednn" and not backend.fused
            with torch.no_grad():
                scores = backend.scorer(critic, torch.randn(4, 9))(torch.rand(4, 8, 2))
        assert scores.shape == (4, 8) and torch.isfinite(scores).all()
    finally:
        fused._library.cache_clear()  # the next caller builds (or finds) the real one


def test_a_new_build_removes_the_caches_stale_builds(monkeypatch, tmp_path):
    """Each version of the kernel's source gets its own cached build; building one removes the others (and
    keeps what is not a build of the kernel)."""
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cache = tmp_path / "qtopt_torchrl"
    cache.mkdir()
    (cache / "fused_mlp-0123456789abcdef.so").write_bytes(b"an old version")
    (cache / "notes.txt").write_text("not ours")
    try:
        built = fused._build(compiler)
    except RuntimeError as err:  # (a compiler without AMX intrinsics)
        pytest.skip(f"the kernel does not compile here: {err}")
    assert sorted(p.name for p in cache.iterdir()) == sorted([built.name, "notes.txt"])
    assert fused._build(compiler) == built  # (found, not rebuilt: still there)


class _PlainScorer:
    """A scorer without ``maximize``: ``cem_maximize`` then runs its own loop over it."""

    def __init__(self, score):
        self.score = score

    def __call__(self, actions):
        return self.score(actions)


@needs_kernel
@pytest.mark.parametrize(
    "act_dim, samples, batch",
    # 50: a partial second block per state; 20: one block a round; 1 state: a thread with none
    [(2, 64, 500), (6, 50, 500), (3, 20, 7), (2, 64, 1)],
)
def test_the_kernel_cem_is_cem_maximize_over_the_kernel_scores(act_dim, samples, batch):
    """From the same draws, the kernel's CEM (each state's rounds on one thread) ends on
    the best score that ``cem_maximize``'s loop over the same scorer finds. Where two candidates round to the
    same bf16 input they tie, and the two break the tie differently (measured: 0.4-3% of states pick another
    action, of the same score); the returned action scores its returned score."""
    torch.manual_seed(0)
    critic = MLPCritic(9, act_dim, [256, 256])
    with torch.no_grad():  # a trained critic's scale: Q of order 10, clearly action-dependent
        critic.action_layer.weight.mul_(5)
        critic.head.weight.mul_(20)
    states, low, high = torch.randn(batch, 9), -2 * torch.ones(act_dim), torch.ones(act_dim)  # an off-centre box
    config = CEMConfig(samples, 6, 2)
    noise = torch.randn(2, batch, samples, act_dim)
    with torch.no_grad():
        scorer = KERNEL.scorer(critic, states)
        assert isinstance(scorer, fused.FusedScorer)
        action, score = cem_maximize(scorer, low, high, batch, config, noise)
        loop_action, loop_score = cem_maximize(_PlainScorer(scorer), low, high, batch, config, noise)
        rescored = scorer(action.unsqueeze(1)).squeeze(1)
    scale = loop_score.abs().max()
    assert ((score - loop_score).abs() <= 1e-6 * scale).float().mean() >= 0.97
    assert ((action - loop_action).abs().max(1).values < 1e-5).float().mean() >= 0.9
    assert torch.allclose(rescored, score, rtol=0, atol=1e-6 * scale.item())
    assert ((action >= low) & (action <= high)).all()


@needs_kernel
def test_the_kernels_own_draws_are_independent_standard_normals():
    """The normals the kernel's CEM draws for itself (``own_normals``: SplitMix64, Box-Muller, polynomial
    ln / sin / cos): over 400,000 draws, Kolmogorov-Smirnov against N(0, 1) under its 1% critical value
    (measured: 0.0013 against 0.0026), the moments within 4 standard errors, and no correlation between
    streams, neighbours or the two halves of a Box-Muller pair (nor between their squares, which a bad
    radius would correlate); each stream a function of (seed, stream) alone."""
    draws = torch.stack([fused.own_normals(11, stream, 4000) for stream in range(100)])  # [100 streams, 4000]
    z, n = draws.flatten(), draws.numel()
    se = n**-0.5
    ordered = z.sort().values
    cdf = torch.special.ndtr(ordered.double())
    ks = torch.maximum(torch.arange(1, n + 1) / n - cdf, cdf - torch.arange(n) / n).max().item()
    assert ks < 1.63 * se
    assert abs(z.mean().item()) < 4 * se and abs(z.var().item() - 1) < 4 * 2**0.5 * se
    assert abs((z**4).mean().item() - 3) < 4 * 96**0.5 * se  # kurtosis: the tails
    corr = lambda a, b: torch.corrcoef(torch.stack([a, b]))[0, 1].item()  # noqa: E731
    pairs = 2 * (draws.shape[1] // 2)
    for a, b in [
        (draws[:-1].flatten(), draws[1:].flatten()),  # stream k against stream k + 1
        (draws[:, :-1].flatten(), draws[:, 1:].flatten()),  # neighbours
        (draws[:, 0:pairs:2].flatten(), draws[:, 1:pairs:2].flatten()),  # a pair's two normals
        (draws[:, 0:pairs:2].flatten() ** 2, draws[:, 1:pairs:2].flatten() ** 2),
    ]:
        assert abs(corr(a, b)) < 4 * (2 / n) ** 0.5 * 2
    assert torch.equal(fused.own_normals(11, 3, 50), draws[3, :50])  # (a prefix: n of any size)
    assert not torch.equal(fused.own_normals(12, 3, 50), draws[3, :50])


@needs_kernel
def test_the_kernels_cem_on_its_own_draws_is_seeded_by_torch_and_as_good_as_the_torch_loops():
    """Without draws given, the kernel's CEM draws its own, seeded from torch's generator: the same
    ``torch.manual_seed`` gives the same actions, another seed other ones, and the choices are worth what
    the torch loop's (torch's draws) are: the mean value gap within 4 standard errors of 0."""
    torch.manual_seed(0)
    critic = MLPCritic(9, 2, [256, 256])
    with torch.no_grad():
        critic.action_layer.weight.mul_(5)
        critic.head.weight.mul_(20)
    states, low, high = torch.randn(2000, 9), -torch.ones(2), torch.ones(2)
    config = CEMConfig()
    runs = {}
    with torch.no_grad():
        scorer = KERNEL.scorer(critic, states)
        for name, seed, score in (("own", 5, scorer), ("again", 5, scorer), ("other", 6, scorer), ("loop", 5, _PlainScorer(scorer))):
            torch.manual_seed(seed)
            runs[name] = cem_maximize(score, low, high, 2000, config)[0]
        value = {name: critic(states, action).squeeze(-1) for name, action in runs.items()}
    assert torch.equal(runs["own"], runs["again"]) and not torch.equal(runs["own"], runs["other"])
    threads = torch.get_num_threads()
    try:  # the same answers on one thread: which thread takes which state, and in which order, changes nothing
        torch.set_num_threads(1)
        torch.manual_seed(5)
        with torch.no_grad():
            assert torch.equal(cem_maximize(scorer, low, high, 2000, config)[0], runs["own"])
    finally:
        torch.set_num_threads(threads)
    gap = value["own"] - value["loop"]
    assert abs(gap.mean().item()) < 4 * gap.std().item() / 2000**0.5
    assert ((runs["own"] >= low) & (runs["own"] <= high)).all()


@needs_kernel
@pytest.mark.parametrize(
    "batch, n, m, per_sample, kappa",
    [(256, 100, 100, False, 1.0), (7, 32, 29, True, 0.002), (3, 5, 17, False, 0.5)],  # Q2R-Opt's; IQN-like, M % 16 != 0
)
def test_the_kernel_quantile_huber_loss_and_its_gradient_are_torchs(batch, n, m, per_sample, kappa):
    """``quantile_huber_loss`` on the kernel (one pass over the pairs, gradient included) equals the torch
    formula, value and gradient, within fp32 summation-order error (measured: 1e-7 to 3e-7 relative); a backend with
    the kernels on computes it there (``precision.fused``, at any ``precision.cem``), one without them by the formula."""
    from qtopt_torchrl.fast import REFERENCE
    from qtopt_torchrl.fast.quantile import fused_quantile_huber_loss
    from qtopt_torchrl.objectives.functional import quantile_huber_loss

    g = torch.Generator().manual_seed(batch)
    pred = torch.randn(batch, n, generator=g).requires_grad_()
    target = torch.randn(batch, m, generator=g)
    taus = torch.rand(batch, n, generator=g) if per_sample else torch.rand(n, generator=g)
    weights = torch.rand(batch, generator=g)  # as PER's importance weights enter
    assert fused.fused_quantile_applies(pred, target, taus)
    assert not fused.fused_quantile_applies(pred, target.clone().requires_grad_(), taus)  # (gradients it does not give)
    results = {}
    for kernel in (True, False):
        loss = fused_quantile_huber_loss(pred, target, taus, kappa) if kernel else quantile_huber_loss(pred, target, taus, kappa)
        results[kernel] = (loss.detach(), *torch.autograd.grad((loss * weights).sum(), pred))
    for got, want in zip(results[True], results[False]):
        assert torch.allclose(got, want, rtol=1e-5, atol=1e-6 * want.abs().max().item())
    kernel_grad = lambda loss: "QuantileHuber" in type(loss.grad_fn).__name__  # noqa: E731
    assert kernel_grad(Backend.choose("fp32", "cpu").quantile_huber(pred, target, taus, kappa))
    for off in (Backend.choose("fp32", "cpu", fused=False), REFERENCE):
        loss = off.quantile_huber(pred, target, taus, kappa)
        assert not kernel_grad(loss) and torch.equal(loss, quantile_huber_loss(pred, target, taus, kappa))


def _iqn_formula(features, taus, weight, bias):
    """IQN's last-layer quantiles without the head bias, as torch writes them (``IQNCritic.tau_embedding``):
    ``sum_j features[b, j] relu(cos(pi i tau) . weight[j] + bias[j])``."""
    i = torch.arange(weight.shape[1], dtype=taus.dtype)
    phi = torch.relu(torch.cos(torch.pi * taus.unsqueeze(-1) * i) @ weight.T + bias)  # [B, T, H]
    return (phi * features.unsqueeze(1)).sum(-1)


@needs_kernel
@pytest.mark.parametrize(
    "batch, taus, cosines, hidden",
    [(256, 32, 64, 256), (7, 5, 10, 40), (3, 33, 64, 48), (2, 70, 33, 96)],  # paper sizes; padding of T, n, H, blocks
)
def test_the_iqn_head_kernel_is_the_formula_to_3e_5_values_and_gradients(batch, taus, cosines, hidden):
    """``fused_iqn_head`` (two-part bf16 splits, three tile products, fp32 accumulation) against the torch formula in
    fp64: values and gradients within 3e-5 of their scale (measured: 3e-6 to 9e-6; the formula on bf16-rounded inputs,
    what one bf16 product per fp32 one would give, is 1e-3 to 6e-2 off, and the six-product fp32 kernel was 3e-7).
    A pre-activation within 1e-4 of its scale from the ReLU's kink may fall either side of it at this precision (as
    at fp32's, more rarely), so the rows that hold one get no upstream gradient: the weight's and the bias's gradients
    are then the formula's wherever it is defined without ambiguity (at paper sizes ~800 of 2M pre-activations)."""
    g = torch.Generator().manual_seed(batch + taus)
    features = torch.randn(batch, hidden, generator=g).requires_grad_()
    fractions = torch.rand(batch, taus, generator=g)
    weight = (torch.randn(hidden, cosines, generator=g) / cosines**0.5).requires_grad_()
    bias = (torch.randn(hidden, generator=g) * 0.1).requires_grad_()
    upstream = torch.randn(batch, taus, generator=g)
    i = torch.arange(cosines, dtype=torch.float64)
    pre = torch.cos(torch.pi * fractions.double().unsqueeze(-1) * i) @ weight.detach().double().T + bias.detach().double()
    kink = (pre.abs() < 1e-4 * pre.abs().max()).any(-1)  # [B, T]
    upstream[kink] = 0.0
    assert fused.fused_iqn_applies(features, fractions, weight)
    assert not fused.fused_iqn_applies(features, fractions.clone().requires_grad_(), weight)
    inputs = (features, weight, bias)
    z = fused.fused_iqn_head(features, fractions, weight, bias)
    got = (z.detach(), *torch.autograd.grad((z * upstream).sum(), inputs))
    as64 = [t.detach().double().requires_grad_() for t in inputs]
    z64 = _iqn_formula(as64[0], fractions.double(), *as64[1:])
    want = (z64.detach(), *torch.autograd.grad((z64 * upstream.double()).sum(), as64))
    for name, kernel, reference in zip(["z", "features", "weight", "bias"], got, want):
        err = (kernel.double() - reference).abs().max().item() / reference.abs().max().item()
        assert err <= 3e-5, f"{name}: the kernel is {err:.3g} of the values' scale from the fp64 formula"


@needs_kernel
@pytest.mark.parametrize("noisy", [None, 0.5], ids=["plain", "noisy"])
def test_the_iqn_critic_runs_its_quantiles_on_the_kernel_with_torchs_values_and_gradients(noisy):
    """A fast backend's ``quantiles`` of an IQN critic (embedding at the last layer, ``fast.quantile``) takes the kernel
    on fp32 CPU tensors, in the CEM's sample layout too, and gives the values and the gradients of every parameter that
    torch's modules give with ``precision.fused`` off; the embedding at the first layer keeps torch's path."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from qtopt_torchrl.fast import quantile as fq
    from qtopt_torchrl.modules import IQNCritic

    torch.manual_seed(3)
    critic = IQNCritic(9, 2, [64, 48], noisy_sigma=noisy)
    obs, act = torch.randn(16, 9), torch.rand(16, 2) * 2 - 1
    taus = torch.rand(16, 32)
    results = {}
    for kernel in (True, False):
        backend = Backend.choose("fp32", "cpu", fused=kernel)
        assert backend.fused == kernel
        critic.zero_grad()
        with set_exploration_type(ExplorationType.RANDOM):  # (a noisy head's noise on, as in the loss)
            z, _ = backend.quantiles(critic, obs, act, taus=taus)
        assert (type(z.grad_fn).__name__ == "ViewBackward0"
                and "IQNHead" in type(z.grad_fn.next_functions[0][0].next_functions[0][0]).__name__) == kernel
        (z * torch.linspace(-1, 1, 32)).sum().backward()
        with torch.no_grad():  # the CEM's layout, [B, S, A] actions and shared fractions
            hidden = critic.hidden(obs, act.unsqueeze(1).expand(-1, 3, -1))
            sampled = fq.quantiles_at(critic, hidden, taus[0], backend.fused)
        results[kernel] = [z.detach(), sampled, *(p.grad.clone() for p in critic.parameters())]
    for got, want in zip(results[True], results[False]):
        assert torch.allclose(got, want, rtol=1e-5, atol=1e-5 * want.abs().max().item())
    first = IQNCritic(9, 2, [16, 16], embedding_layer="first")
    z, _ = Backend.choose("fp32", "cpu").quantiles(first, obs, act, taus=taus)
    assert "IQNHead" not in type(z.grad_fn.next_functions[0][0]).__name__


@needs_kernel
def test_the_iqn_targets_theta1_and_theta2_in_one_kernel_pass_are_the_two_torch_passes():
    """``QuantileQTOptLoss.compute_target`` of an IQN critic evaluates theta1 and theta2 in one kernel pass at the
    same fractions (``fused_iqn_heads``: their cosines computed once); the same targets, from the same random
    draws, as torch's two passes with ``precision.fused`` off (the CEM's fp32 scorer in both, so a* is the same), and
    as the reference backend's (the modules' own passes)."""
    from tensordict import TensorDict

    from qtopt_torchrl.modules import IQNCritic
    from qtopt_torchrl.objectives import QuantileQTOptLoss

    torch.manual_seed(5)
    loss = QuantileQTOptLoss(IQNCritic(9, 2, [64, 48]), -torch.ones(2), torch.ones(2), cem=CEMConfig(16, 4, 2),
                             precision="fp32", num_target_taus=24)
    with torch.no_grad():  # theta2 apart from theta1, so that the lower-mean choice has two to choose from
        for p in loss.lagged_value_network_params.values(include_nested=True, leaves_only=True):
            p.add_(torch.randn_like(p) * 0.05)
    batch = TensorDict({"next": {"observation": torch.randn(32, 9), "reward": torch.randn(32, 1),
                                 "terminated": torch.rand(32, 1) < 0.2}}, [32])
    targets, calls = {}, []
    original = fused.fused_iqn_heads
    import qtopt_torchrl.fast.quantile as quantile

    quantile.fused_iqn_heads = lambda taus, heads: calls.append(len(heads)) or original(taus, heads)
    try:
        for kernel in (True, False, None):
            loss.backend = Backend.choose("fp32", "cpu", fused=kernel) if kernel is not None else Backend.reference()
            torch.manual_seed(11)
            targets[kernel] = loss.compute_target(batch)
    finally:
        quantile.fused_iqn_heads = original
    assert calls == [2]
    for other in (True, None):
        assert torch.allclose(targets[other], targets[False], rtol=1e-5, atol=1e-5 * targets[False].abs().max().item())
