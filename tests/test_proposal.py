"""The learned proposal of ``search.kind=proposal`` (``modules.search.ProposalSearch``, Amortized Q-learning) and the
acting CEM started from it (``cem.start=proposal``).

As in ``tests/test_search.py``, a critic whose best action is known in advance (``helpers.QuadraticCritic``: the
peak is the state's first A features) in the asymmetric box [-2, 0.5]^A, so that a proposal or a search that forgot
to map box units to actions lands in the wrong place; "within 10%" is the distance over the box's diagonal.
"""
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from helpers import QuadraticCritic
from qtopt_torchrl.modules import CEMActor, CEMConfig
from qtopt_torchrl.modules.search import Proposal, ProposalSearch, SearchConfig

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"
LOW, HIGH = -2.0, 0.5
EXTRA = 3  # observation features the critic ignores (the proposal must learn to)


def _box(dim):
    return torch.full((dim,), LOW), torch.full((dim,), HIGH)


def _relative_distance(action, target, low, high):
    return ((action - target).norm(dim=-1) / (high - low).norm()).reshape(-1)


def _states(dim, where, n=128):
    """``(observations [n, dim + EXTRA], their best actions in the box [n, dim])``: a peak beyond the upper corner
    (the best action is the corner), or one inside the box, off its centre, that varies from state to state."""
    low, high = _box(dim)
    g = torch.Generator().manual_seed(1)
    if where == "corner":
        peak = torch.full((n, dim), HIGH + 1.0) + 0.3 * torch.rand(n, dim, generator=g)
        best = high.expand(n, dim)
    else:
        inside = low + (high - low) * torch.linspace(0.2, 0.7, dim)
        peak = best = inside + (high - low) * 0.1 * (torch.rand(n, dim, generator=g) * 2 - 1)
    return torch.cat([peak, torch.randn(n, EXTRA, generator=g)], dim=-1), best


def _score(critic, observation):
    embedding = critic.embed_state(observation)
    return lambda a: critic.value_from_embedding(embedding, a).squeeze(-1)


def _lean_proposal_cem() -> CEMConfig:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["recipe=lean_proposal"])
    assert cfg.search.kind == "proposal" and cfg.cem.start == "proposal"
    return CEMConfig(**cfg.cem)


def _hand_gradients(proposal: Proposal, x, target):
    """The gradient of ``mean((mu(x) - target)^2)`` with respect to the proposal's two-hidden-layer MLP's
    parameters, by hand: ``[dW0, db0, dW1, db1, dW2, db2]``."""
    (w0, b0), (w1, b1), (w2, b2) = [(layer.weight.detach(), layer.bias.detach()) for layer in proposal.net[::2]]
    h0 = (x @ w0.T + b0).clamp_min(0)
    h1 = (h0 @ w1.T + b1).clamp_min(0)
    mu = torch.tanh(h1 @ w2.T + b2)
    d_mu = 2 * (mu - target) / mu.numel()
    d2 = d_mu * (1 - mu.square())
    d1 = (d2 @ w2) * (h1 > 0)
    d0 = (d1 @ w1) * (h0 > 0)
    return [d0.T @ x, d0.sum(0), d1.T @ h0, d1.sum(0), d2.T @ h1, d2.sum(0)]


def test_the_proposal_step_is_adams_first_step_down_the_mse():
    torch.manual_seed(0)
    lr = 1e-3
    search = ProposalSearch(SearchConfig(kind="proposal", proposal_hidden=[16, 8], proposal_lr=lr), 3, 5)
    x = torch.randn(32, 5)
    target = torch.rand(32, 3) * 2 - 1  # a* in box units
    before = [p.detach().clone() for p in search.proposal.parameters()]
    grads = _hand_gradients(search.proposal, x, target)
    mse = (search.proposal(x) - target).square().mean().item()
    loss = search.fit(x, target)
    assert loss.item() == pytest.approx(mse)
    assert (search.proposal(x) - target).square().mean().item() < mse
    # Adam's first step from zero moments (bias-corrected): -lr * g / (|g| + eps), each parameter
    for p, p0, g in zip(search.proposal.parameters(), before, grads, strict=True):
        torch.testing.assert_close(p.detach() - p0, -lr * g / (g.abs() + 1e-8), rtol=1e-4, atol=1e-9)


def test_the_targets_step_on_plain_tensors_is_fits_step_through_autograd():
    """``maximize`` steps the proposal on plain tensors (``Proposal.plain_forward`` / ``plain_gradients``,
    ``plain_fit``) where nothing hooks it: autograd's ops, so the gradients, the parameters and Adam's moments
    are ``fit``'s, bit for bit, over three targets; a hook on the proposal (or a patched ``forward``) takes
    ``fit``'s path."""
    import copy

    torch.manual_seed(0)
    low, high = _box(3)
    plain = ProposalSearch(SearchConfig(kind="proposal", proposal_hidden=[16, 8]), 3, 5)
    through_autograd = copy.deepcopy(plain)
    through_autograd._plain = lambda: False
    assert plain._plain()
    x, target = torch.randn(32, 5), torch.rand(32, 3) * 2 - 1
    proposed, inputs = plain.proposal.plain_forward(x)
    assert torch.equal(proposed, plain.proposal(x))
    grads = plain.proposal.plain_gradients(proposed, inputs, 2 * (proposed - target) / proposed.numel())
    for g, w in zip(grads, _hand_gradients(plain.proposal, x, target), strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-7)
    source, index = torch.zeros(32, dtype=torch.long), torch.arange(32)

    def score(a):
        return -(a - 0.25).square().sum(-1)

    for seed in range(3):
        torch.manual_seed(seed)
        got = plain.maximize(score, low, high, 32, source, index, observation=x)
        torch.manual_seed(seed)
        want = through_autograd.maximize(score, low, high, 32, source, index, observation=x)
        assert torch.equal(got, want)
    for p, q in zip(plain.proposal.parameters(), through_autograd.proposal.parameters(), strict=True):
        assert torch.equal(p, q) and p.grad is None
    for s, t in zip(plain.optimizer.state.values(), through_autograd.optimizer.state.values(), strict=True):
        assert torch.equal(s["exp_avg"], t["exp_avg"]) and torch.equal(s["exp_avg_sq"], t["exp_avg_sq"])
    handle = plain.proposal.net[0].register_forward_hook(lambda *args: None)
    assert not plain._plain()
    handle.remove()
    assert plain._plain()


def test_the_targets_candidates_hold_the_proposal_its_neighbours_and_the_uniform_draws():
    torch.manual_seed(0)
    low, high = _box(3)
    mid, half = (high + low) / 2, (high - low) / 2
    config = SearchConfig(kind="proposal", local_samples=5, local_std=0.05, uniform_samples=3)
    search = ProposalSearch(config, 3, 4)
    assert config.candidates == 1 + 1 + 5 + 3
    x = torch.randn(6, 4)
    calls = []

    def score(a):
        calls.append(a.clone())
        return -(a - 0.25).square().sum(-1)

    with torch.no_grad():
        mu = search.proposal(x)
    source, index = torch.zeros(6, dtype=torch.long), torch.arange(6)
    torch.manual_seed(7)
    action = search.maximize(score, low, high, 6, source, index, observation=x)
    torch.manual_seed(7)  # the draws' order: the uniform draws first, then the local ones
    uniform = torch.rand(6, 3, 3) * 2 - 1
    (first,) = calls
    assert first.shape == (6, 10, 3)  # one scoring call over every candidate
    torch.testing.assert_close(first[:, 1], torch.addcmul(mid, half, mu), rtol=0, atol=0)  # mu(s') exactly
    torch.testing.assert_close(first[:, -3:], torch.addcmul(mid, half, uniform), rtol=0, atol=0)
    torch.testing.assert_close(first[:, 0], first[:, -3])  # nothing remembered: the first uniform draw stands in
    local = first[:, 2:7]
    assert ((local - first[:, 1:2]).abs() <= 5 * 0.05 * half + 1e-6).all()  # around mu(s'), not around the memory
    best = first.gather(1, score(first).argmax(-1).view(-1, 1, 1).expand(-1, 1, 3)).squeeze(1)
    torch.testing.assert_close(action, best)
    u = (action - mid) / half
    torch.testing.assert_close(search.remembered(source, index, 6), u)
    # then the proposal stepped toward a*; the next visit's first candidate is the remembered a*
    with torch.no_grad():
        assert (search.proposal(x) - u).square().mean() < (mu - u).square().mean()
    calls.clear()
    search.maximize(score, low, high, 6, source, index, observation=x)
    torch.testing.assert_close(calls[0][:, 0], action)
    with pytest.raises(ValueError, match="pass the next observations"):
        search.maximize(score, low, high, 6, source, index)


@pytest.mark.parametrize("dim", [2, 6, 8])
@pytest.mark.parametrize("where", ["corner", "inside"])
def test_the_proposal_and_the_cem_started_from_it_reach_the_best_action(dim, where):
    # 50 target searches of the same 128 transitions (one Bellman update each); the proposal is regressed onto
    # their best candidates, and the lean_proposal recipe's acting CEM (64 / 8 / 4 from std 0.05 around it) refines.
    torch.manual_seed(0)
    low, high = _box(dim)
    mid, half = (high + low) / 2, (high - low) / 2
    observation, best = _states(dim, where)
    critic = QuadraticCritic(dim)
    search = ProposalSearch(SearchConfig(kind="proposal"), dim, dim + EXTRA)
    with torch.no_grad():
        untrained = _relative_distance(torch.addcmul(mid, half, search.proposal(observation)), best, low, high).mean()
    source, index = torch.zeros(128, dtype=torch.long), torch.arange(128)
    for _ in range(50):
        search.maximize(_score(critic, observation), low, high, 128, source, index, observation=observation)
    with torch.no_grad():
        proposed = torch.addcmul(mid, half, search.proposal(observation))
    distance = _relative_distance(proposed, best, low, high)
    assert distance.mean() < 0.1 and distance.mean() < 0.5 * untrained, (distance.mean(), untrained)
    actor = CEMActor(critic, low, high, _lean_proposal_cem(), proposal=search.proposal)
    action = actor.act(observation)
    assert (action >= low).all() and (action <= high).all()
    distance = _relative_distance(action, best, low, high)
    assert distance.mean() < 0.1, distance.mean()
    assert distance.quantile(0.9) < 0.15, distance.quantile(0.9)


def test_the_acting_cem_starts_at_the_proposal_and_scores_it():
    # A critic whose peak is the proposal's own action: the proposal is a first-round candidate, so the CEM returns
    # it exactly (no draw of a Gaussian hits it); started at the centre, the same CEM does not.
    torch.manual_seed(0)
    low, high = _box(2)
    mid, half = (high + low) / 2, (high - low) / 2
    proposal = Proposal(4, 2, (16,))
    x = torch.randn(8, 4)
    with torch.no_grad():
        peak = torch.addcmul(mid, half, proposal(x))
    critic = QuadraticCritic(2)
    observation = torch.cat([peak, x], dim=-1)  # (the critic reads the peak, the proposal all of it)

    class Reads(torch.nn.Module):  # the proposal of the observations' last 4 features
        def forward(self, obs):
            return proposal(obs[..., 2:])

    config = CEMConfig(16, 4, 2, 0.5, start="proposal")
    action = CEMActor(critic, low, high, config, proposal=Reads()).act(observation)
    torch.testing.assert_close(action, peak, rtol=0, atol=0)
    centred = CEMActor(critic, low, high, CEMConfig(16, 4, 2, 0.5)).act(observation)
    assert (centred - peak).abs().max() > 1e-4
    with pytest.raises(ValueError, match="cem.start=proposal .* has none"):
        CEMActor(critic, low, high, config).act(observation)


def test_the_proposal_and_its_adam_moments_survive_a_state_dict_round_trip():
    torch.manual_seed(0)
    low, high = _box(2)
    x = torch.randn(16, 5)
    search = ProposalSearch(SearchConfig(kind="proposal", proposal_hidden=[8]), 2, 5)
    source, index = torch.zeros(16, dtype=torch.long), torch.arange(16)
    for _ in range(3):
        search.maximize(lambda a: -a.square().sum(-1), low, high, 16, source, index, observation=x)
    state = search.state_dict()
    torch.manual_seed(1)
    other = ProposalSearch(SearchConfig(kind="proposal", proposal_hidden=[8]), 2, 5)
    assert not torch.equal(other.proposal.net[0].weight, search.proposal.net[0].weight)
    other.load_state_dict(state)
    for p, q in zip(other.proposal.parameters(), search.proposal.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    ours, theirs = search.optimizer.state_dict()["state"], other.optimizer.state_dict()["state"]
    assert len(ours) == len(theirs) == 4
    for i in ours:
        for key in ("step", "exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(theirs[i][key], ours[i][key], rtol=0, atol=0)
        assert theirs[i]["exp_avg"].data_ptr() != ours[i]["exp_avg"].data_ptr()  # a copy, not the same moments
    torch.testing.assert_close(other.remembered(source, index, 16), search.remembered(source, index, 16))
    # the next step is the same step
    torch.manual_seed(2)
    search.maximize(lambda a: -a.square().sum(-1), low, high, 16, source, index, observation=x)
    torch.manual_seed(2)
    other.maximize(lambda a: -a.square().sum(-1), low, high, 16, source, index, observation=x)
    for p, q in zip(other.proposal.parameters(), search.proposal.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_the_loss_searches_from_the_next_states_and_keeps_the_proposal_out_of_the_critics_parameters():
    from tensordict import TensorDict

    from qtopt_torchrl.modules import MLPCritic
    from qtopt_torchrl.modules.critic import critic_module
    from qtopt_torchrl.objectives import QTOptLoss, make_search

    torch.manual_seed(0)
    critic = critic_module(MLPCritic(5, 2, [16]))
    search = make_search(SearchConfig(kind="proposal", proposal_hidden=[8]), 2, critic)
    assert isinstance(search, ProposalSearch)
    loss = QTOptLoss(critic, -torch.ones(2), torch.ones(2), search=search)
    assert loss.proposal is search.proposal
    trained = {id(p) for p in loss.parameters()}
    assert trained and not any(id(p) in trained for p in search.proposal.parameters())
    assert any(key.startswith("search.proposal.") for key in loss.state_dict())
    g = torch.Generator().manual_seed(3)
    batch = TensorDict({"observation": torch.randn(32, 5, generator=g), "action": torch.rand(32, 2, generator=g),
                        "next": {"observation": torch.randn(32, 5, generator=g), "reward": torch.randn(32, 1, generator=g),
                                 "terminated": torch.zeros(32, 1, dtype=torch.bool)}}, [32])
    seen = []
    proposal_forward = search.proposal.forward
    search.proposal.forward = lambda obs: seen.append(obs) or proposal_forward(obs)
    before = [p.detach().clone() for p in search.proposal.parameters()]
    loss.compute_target(batch)
    assert len(seen) == 1 and torch.equal(seen[0], batch["next", "observation"])
    assert all(not torch.equal(p, p0) for p, p0 in zip(search.proposal.parameters(), before))
