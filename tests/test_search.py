"""The max over actions reaches the whole box: the acting CEM of ``recipe=lean`` and the target's ``MemorySearch``.

A critic whose best action is a corner of the box (or a point inside it) is known in advance
(``helpers.QuadraticCritic``: the peak is the state's first A features). "Within 10% of the corner" is the
distance to it over the box's diagonal. The box is not symmetric ([-2, 0.5] per dimension), so a search that
forgot to scale from box units to actions lands in the wrong place.
"""
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from helpers import QuadraticCritic
from qtopt_torchrl.modules import CEMActor, CEMConfig
from qtopt_torchrl.modules.search import MemorySearch, SearchConfig

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"
LOW, HIGH = -2.0, 0.5


def _box(dim):
    return torch.full((dim,), LOW), torch.full((dim,), HIGH)


def _recipe_cem(recipe: str) -> CEMConfig:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return CEMConfig(**compose(config_name="config", overrides=[f"recipe={recipe}"]).cem)


def _relative_distance(action, target, low, high):
    return ((action - target).norm(dim=-1) / (high - low).norm()).reshape(-1)


def _peaks(dim, where):
    low, high = _box(dim)
    if where == "corner":  # the peak beyond the box's upper corner: the best action in the box is that corner
        return torch.full((dim,), HIGH + 1.0), high
    inside = low + (high - low) * torch.linspace(0.2, 0.7, dim)  # a point inside, off the centre
    return inside, inside


@pytest.mark.parametrize("dim", [2, 6, 8])
@pytest.mark.parametrize("where", ["corner", "inside"])
@pytest.mark.parametrize("output", ["best", "mean"])
def test_lean_acting_cem_finds_the_best_action_anywhere_in_the_box(dim, where, output):
    # (output=mean returns the last elites' mean: on a peak it sits where the best candidate does)
    torch.manual_seed(0)
    low, high = _box(dim)
    peak, best = _peaks(dim, where)
    actor = CEMActor(QuadraticCritic(dim), low, high, replace(_recipe_cem("lean"), output=output))
    action = actor.act(peak.expand(256, dim))
    assert (action >= low).all() and (action <= high).all()
    distance = _relative_distance(action, best, low, high)
    assert distance.mean() < 0.1, distance.mean()
    assert distance.quantile(0.9) < 0.15, distance.quantile(0.9)


@pytest.mark.parametrize("dim", [2, 6, 8])
def test_tuned_v1_narrow_cem_cannot_reach_the_corner(dim):
    # What the lean recipe's acting search fixes: tuned_v1's CEM starts at the centre with std 0.1 and refits
    # three times, a cap on the size of its actions rather than a maximiser over the box.
    torch.manual_seed(0)
    low, high = _box(dim)
    peak, best = _peaks(dim, "corner")
    actor = CEMActor(QuadraticCritic(dim), low, high, _recipe_cem("tuned_v1"))
    distance = _relative_distance(actor.act(peak.expand(256, dim)), best, low, high)
    assert distance.mean() > 0.3, distance.mean()


def test_raw_refit_reaches_a_corner_the_clipped_refit_stops_short_of():
    # The peak on the corner itself (8-D): the clipped refit's std shrinks while its mean is still inside the box
    # (0.099 of the diagonal away, on average); the raw refit's mean passes the corner, and most of its last
    # round's draws land on it (0.040).
    low, high = _box(8)
    best = high
    peak = best
    distances = {}
    for refit in ("clipped", "raw"):
        torch.manual_seed(0)
        actor = CEMActor(QuadraticCritic(8), low, high, CEMConfig(64, 8, 4, 1.0, refit=refit))
        distances[refit] = _relative_distance(actor.act(peak.expand(512, 8)), best, low, high).mean()
    assert distances["raw"] < 0.1 and distances["raw"] < 0.6 * distances["clipped"], distances


def _score(critic, peak, batch):
    embedding = critic.embed_state(peak.expand(batch, -1))
    return lambda a: critic.value_from_embedding(embedding, a).squeeze(-1)


@pytest.mark.parametrize("dim", [2, 6, 8])
@pytest.mark.parametrize("where", ["corner", "inside"])
def test_memory_search_climbs_to_the_best_action_over_a_transitions_visits(dim, where):
    # Each call is one Bellman update that samples these transitions again: 13 candidates a visit.
    torch.manual_seed(0)
    low, high = _box(dim)
    peak, best = _peaks(dim, where)
    search = MemorySearch(SearchConfig(kind="memory"), dim)
    source, index = torch.zeros(128, dtype=torch.long), torch.arange(128)
    score = _score(QuadraticCritic(dim), peak, 128)
    first = search.maximize(score, low, high, 128, source, index)
    for _ in range(40):
        action = search.maximize(score, low, high, 128, source, index)
    distance = _relative_distance(action, best, low, high)
    assert distance.mean() < 0.05, distance.mean()
    assert distance.mean() < 0.5 * _relative_distance(first, best, low, high).mean()
    # without its memory the same 13 candidates a call stay a random search
    torch.manual_seed(0)
    fresh = MemorySearch(SearchConfig(kind="memory"), dim).maximize(score, low, high, 128)
    assert _relative_distance(fresh, best, low, high).mean() > 2 * distance.mean()


def test_memory_search_scores_its_candidates_in_one_call_and_remembers_the_best():
    low, high = _box(3)
    search = MemorySearch(SearchConfig(kind="memory", local_samples=5, uniform_samples=2), 3)
    calls = []

    def score(a):
        calls.append(a.clone())
        return -(a - 0.25).square().sum(-1)

    source = torch.tensor([0, 1, 0, 1])
    index = torch.tensor([7, 2, 3, 9])
    action = search.maximize(score, low, high, 4, source, index)
    assert len(calls) == 1 and calls[0].shape == (4, 1 + 5 + 2, 3)
    # the returned action is the best candidate, and it is remembered in box units at (source, index)
    best = calls[0].gather(1, score(calls[0]).argmax(-1).view(-1, 1, 1).expand(-1, 1, 3)).squeeze(1)
    torch.testing.assert_close(action, best)
    u = (2 * action - (high + low)) / (high - low)
    torch.testing.assert_close(search.remembered(source, index, 4), u)
    # the next visit starts from it: its first candidate is the remembered action
    calls.clear()
    search.maximize(score, low, high, 4, source, index)
    torch.testing.assert_close(calls[0][:, 0], action)
    # a slot overwritten by a new transition is forgotten; the other source's slot of the same index is not
    search.forget(0, torch.tensor([3, 500]))
    remembered = search.remembered(source, index, 4)
    assert remembered[2].isnan().all() and not remembered[[0, 1, 3]].isnan().any()


def test_memory_search_state_survives_a_state_dict_round_trip():
    low, high = _box(2)
    search = MemorySearch(SearchConfig(kind="memory"), 2)
    source, index = torch.zeros(16, dtype=torch.long), torch.arange(16) * 3
    search.maximize(lambda a: -a.square().sum(-1), low, high, 16, source, index)
    other = MemorySearch(SearchConfig(kind="memory"), 2)
    other.load_state_dict(search.state_dict())
    torch.testing.assert_close(other.remembered(source, index, 16), search.remembered(source, index, 16))
    assert not other.remembered(source, index, 16).isnan().any()


@pytest.mark.parametrize("bad", [
    dict(kind="gradient"), dict(uniform_samples=0), dict(local_samples=-1), dict(local_std=0.0), dict(local_std=5.0),
])
def test_search_config_refuses_bad_values(bad):
    with pytest.raises(ValueError, match="search."):
        SearchConfig(**bad)


def test_a_search_started_at_the_transitions_action_climbs_from_it():
    # search.start=action: a transition with nothing remembered starts at its own action (an action the data holds),
    # and with no uniform candidates every candidate stays within a few local steps of it on the first visit.
    low, high = _box(2)
    search = MemorySearch(SearchConfig(kind="memory", local_samples=6, local_std=0.05, uniform_samples=0,
                                       start="action"), 2)
    calls = []

    def score(a):
        calls.append(a.clone())
        return -(a - high).square().sum(-1)

    action = torch.tensor([[-1.5, 0.0], [0.25, -1.0]])
    source, index = torch.zeros(2, dtype=torch.long), torch.tensor([0, 1])
    search.maximize(score, low, high, 2, source, index, action)
    first = calls[0]
    assert first.shape == (2, 7, 2)
    torch.testing.assert_close(first[:, 0], action)
    assert ((first - action.unsqueeze(1)).abs() <= 4 * 0.05 * (high - low) / 2 + 1e-6).all()
    with pytest.raises(ValueError, match="search.uniform_samples=0 must be >= 1 with search.start=uniform"):
        SearchConfig(kind="memory", uniform_samples=0)


def test_the_mean_output_is_the_last_elites_mean_clipped_to_the_box():
    # A critic that scores a candidate by its first coordinate: every round's elites are its 8 largest draws
    # there. output=mean returns their mean (raw draws, clipped), scored; output=best the single best draw.
    class FirstCoordinate(torch.nn.Module):
        def forward(self, observation, action):
            return action[..., :1]

    low, high = _box(3)
    config = CEMConfig(num_samples=16, num_elites=4, num_iterations=1, init_std=0.5, refit="raw", output="mean")
    torch.manual_seed(1)
    noise = torch.randn(1, 5, 16, 3)
    actor = CEMActor(FirstCoordinate(), low, high, config)
    from qtopt_torchrl.modules.cem import cem_maximize, critic_scorer
    scorer = critic_scorer(actor.critic, torch.zeros(5, 3), actor.backend)
    action, score = cem_maximize(scorer, low, high, 5, config, noise)
    drawn = noise[0] * 0.5
    elites = drawn.gather(1, drawn.clamp(-1, 1)[..., 0].topk(4, dim=1).indices.unsqueeze(-1).expand(-1, -1, 3))
    centre, half = (high + low) / 2, (high - low) / 2
    expected = centre + half * elites.mean(dim=1).clamp(-1, 1)
    torch.testing.assert_close(action, expected)
    torch.testing.assert_close(score, expected[:, 0])
