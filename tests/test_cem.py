import pytest
import torch

from helpers import QuadraticCritic
from qtopt_torchrl.fast import Backend
from qtopt_torchrl.fast.scorers import scoring_dtype
from qtopt_torchrl.modules import CEMActor, CEMConfig, cem_maximize


def test_cem_finds_known_argmax_per_state():
    # Each of 64 states has its own optimum inside the box: one batched call must find them all.
    critic = QuadraticCritic(action_dim=3)
    optimum = torch.rand(64, 3) * 1.6 - 0.8
    actor = CEMActor(critic, -torch.ones(3), torch.ones(3), CEMConfig(num_samples=256, num_elites=16, num_iterations=5))
    action = actor.act(optimum)
    assert action.shape == (64, 3)
    assert (action - optimum).abs().max() < 0.1
    # The state half is computed once per call, not once per sample or per iteration.
    assert critic.embed_calls == 1


def test_cem_respects_bounds_and_clips_to_the_face():
    # The optimum (3, -3) lies outside the box [-1, 2] x [-2, 0.5]: the best action is the corner (2, -2).
    critic = QuadraticCritic(action_dim=2)
    low, high = torch.tensor([-1.0, -2.0]), torch.tensor([2.0, 0.5])
    actor = CEMActor(critic, low, high, CEMConfig(num_iterations=4))
    actions = actor.act(torch.tensor([[3.0, -3.0]]).expand(1000, 2))
    assert (actions >= low).all() and (actions <= high).all()
    # Clipped samples land exactly on the faces, so the refit Gaussian settles on the corner
    # (a few states converge early along one face: CEM's usual premature convergence).
    err = (actions - torch.tensor([2.0, -2.0])).abs().max(dim=-1).values
    assert err.quantile(0.95) < 0.02
    assert (err < 1e-6).float().mean() > 0.9


def test_cem_default_qtopt_settings_improve_on_random_search():
    critic = QuadraticCritic(action_dim=2)
    optimum = torch.rand(500, 2) * 2 - 1
    actor = CEMActor(critic, -torch.ones(2), torch.ones(2), CEMConfig())  # 64 / 6 / 2
    err = (actor.act(optimum) - optimum).norm(dim=-1)
    # A single round of 64 uniform samples has a median nearest-sample error of ~0.12 in 2-D.
    assert err.median() < 0.08


def test_cem_one_elite_does_not_collapse_or_nan():
    """One elite refits a zero std; the floor keeps later rounds sampling around it (in box units: the
    box [-2, 2] has half-width 2, so a floor of 0.05 is a std of 0.1 in action units)."""
    critic = QuadraticCritic(action_dim=2)
    rounds = []

    def score(a):  # [4, S, 2] candidates of each round
        rounds.append(a.clone())
        return critic.value_from_embedding(torch.full((4, 2), 0.3), a).squeeze(-1)

    config = CEMConfig(num_samples=256, num_elites=1, num_iterations=6, std_floor=0.05)
    action, best = cem_maximize(score, -2 * torch.ones(2), 2 * torch.ones(2), 4, config)
    assert torch.isfinite(action).all() and torch.isfinite(best).all()
    last = rounds[-1]
    assert torch.isfinite(last).all()
    spread = last.std(dim=1)  # [4, 2]: per state and action dimension, over the candidates
    assert (spread > 0.08).all() and (spread < 0.12).all(), spread


def test_cem_returns_best_scored_action_over_iterations():
    # Score that is best near +0.9 but noisy elsewhere: the returned score must equal the max seen.
    seen = []

    def score(a):
        s = -(a - 0.9).pow(2).sum(-1)
        seen.append(s.max(dim=-1).values)
        return s

    action, best = cem_maximize(score, -torch.ones(1), torch.ones(1), 10, CEMConfig(num_iterations=3))
    assert torch.allclose(best, torch.stack(seen).max(dim=0).values)
    assert torch.allclose(best, -(action - 0.9).pow(2).sum(-1))


def test_cem_config_rejects_inconsistent_values():
    with pytest.raises(ValueError, match="num_elites"):
        CEMConfig(num_samples=4, num_elites=5)
    with pytest.raises(ValueError, match="num_iterations"):
        CEMConfig(num_iterations=0)


def test_scoring_dtype_choices(monkeypatch):
    import qtopt_torchrl.fast.scorers as scorers

    cpu = torch.device("cpu")
    assert scoring_dtype("fp32", cpu) is None
    assert scoring_dtype("bf16", cpu) is torch.bfloat16
    # auto: bf16 exactly where the CPU computes it natively (AMX or AVX-512 BF16), fp32 elsewhere
    for flags, expected in (({"amx_bf16", "avx512f"}, torch.bfloat16), ({"avx512_bf16"}, torch.bfloat16),
                            ({"avx2", "avx512f"}, None), (set(), None)):
        monkeypatch.setattr(scorers, "cpu_flags", lambda flags=flags: frozenset(flags))
        assert scoring_dtype("auto", cpu) is expected, flags
        assert Backend.choose("auto", cpu).dtype is expected and Backend.reference("auto").dtype is expected, flags


def test_a_process_capped_at_avx2_sees_no_avx512_or_amx_flags(monkeypatch, tmp_path):
    # ATEN_CPU_CAPABILITY=avx2 / ONEDNN_MAX_CPU_ISA=AVX2 make torch and oneDNN compute as on an AVX2 CPU: auto then
    # scores in fp32 and the AMX kernel is off, as on that CPU (how an AVX2 machine's speed is measured on a newer one)
    import builtins

    import qtopt_torchrl.fast.kernel as kernel

    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_tile amx_bf16\n")
    real_open = builtins.open
    monkeypatch.setattr(builtins, "open", lambda f, *a, **k: real_open(cpuinfo if f == "/proc/cpuinfo" else f, *a, **k))
    def flags():  # (read once per process; cleared here, and for the tests after this one)
        kernel.cpu_flags.cache_clear()
        return kernel.cpu_flags()

    for name in ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"):
        monkeypatch.delenv(name, raising=False)
    try:
        assert {"avx512_bf16", "amx_bf16"} <= flags()
        for name, value in (("ATEN_CPU_CAPABILITY", "avx2"), ("ONEDNN_MAX_CPU_ISA", "AVX2"), ("DNNL_MAX_CPU_ISA", "SSE41")):
            monkeypatch.setenv(name, value)
            assert flags() == {"fpu", "avx2"}, name
            assert scoring_dtype("auto", torch.device("cpu")) is None, name
            monkeypatch.delenv(name)
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE_AMX")
        assert "amx_bf16" in flags()
    finally:
        kernel.cpu_flags.cache_clear()


def test_cem_starts_at_each_states_initial_mean():
    """init_mean [B, A] (a proposal's action, box units) is the first round's centre, per state: a narrow search
    from it finds an optimum that the same search from the box centre cannot reach; in a box [low, high] that is not
    [-1, 1] the mean is in half-widths around the box's centre."""
    critic = QuadraticCritic(action_dim=2)
    low, high = torch.tensor([0.0, -4.0]), torch.tensor([2.0, 0.0])  # centre (1, -2), half-widths (1, 2)
    optimum = torch.tensor([[1.8, -3.6], [0.3, -0.5]])  # u = (0.8, -0.8) and (-0.7, 0.75)
    config = CEMConfig(num_samples=64, num_elites=6, num_iterations=1, init_std=0.02)
    score = critic.scorer(optimum)
    from_centre, _ = cem_maximize(score, low, high, 2, config)
    assert ((from_centre - torch.tensor([1.0, -2.0])).abs() < 0.2).all()  # stuck near the centre
    u = torch.tensor([[0.8, -0.8], [-0.7, 0.75]])
    from_mean, best = cem_maximize(score, low, high, 2, config, init_mean=u)
    assert (from_mean - optimum).abs().max() < 0.15 and (best > -0.02).all()


def test_the_initial_mean_is_the_first_rounds_first_candidate():
    # (so a CEM started at a proposal's action scores at least as high as it: cem.start=proposal)
    low, high = torch.tensor([-2.0, -2.0]), torch.tensor([0.5, 0.5])
    mid, half = (high + low) / 2, (high - low) / 2
    noise = torch.randn(1, 8, 16, 2)
    u = torch.rand(8, 2) * 2 - 1
    calls = []

    def score(a):
        calls.append(a.clone())
        return -a.square().sum(-1)

    cem_maximize(score, low, high, 8, CEMConfig(16, 4, 1, 0.5), noise, init_mean=u)
    torch.testing.assert_close(calls[0][:, 0], torch.addcmul(mid, half, u))
    rest = (u.unsqueeze(1) + 0.5 * noise[0, :, 1:]).clamp(-1, 1)  # the other draws as before
    torch.testing.assert_close(calls[0][:, 1:], torch.addcmul(mid, half, rest))
    with pytest.raises(ValueError, match="cem.start='top' is not one of centre, proposal"):
        CEMConfig(start="top")
