"""The cross-entropy method over a critic (the *CEM* block of the paper's Fig. 1).

For each state, ``num_samples`` actions are drawn from a diagonal Gaussian that lives in
action-box units (``u = 0`` is the box centre, ``u = +-1`` its faces), clipped to the box and
scored; the Gaussian is refit to the ``num_elites`` best, ``num_iterations`` times. The best
action scored over all iterations is returned. QT-Opt: 64 samples, 6 elites, 2 iterations.

Everything is batched over states: one call scores a ``[B, S, A]`` tensor of candidates.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

from qtopt_torchrl.fast import REFERENCE, Backend, Scorer
from qtopt_torchrl.modules.critic import network_of
# (the cem block's dataclass and options live in the torch-free settings, which config.validate reads)
from qtopt_torchrl.settings import CEM_STARTS as STARTS, OUTPUTS, REFITS, CEMConfig  # noqa: F401


@runtime_checkable
class SearchingScorer(Protocol):
    """A scorer that runs the whole CEM itself, from the given draws or its own (the fused AMX kernel's,
    ``fast.kernel.FusedScorer``: one state's CEM per thread, where the torch loop's dozen small ops a round
    between the scoring passes cost more than the passes); ``cem_maximize`` hands the search to it."""

    def __call__(self, actions: torch.Tensor) -> torch.Tensor: ...

    def maximize(self, low: torch.Tensor, high: torch.Tensor, num_elites: int, init_std: float, std_floor: float,
                 noise: torch.Tensor | None, iterations: int, samples: int) -> tuple[torch.Tensor, torch.Tensor]: ...


def cem_maximize(
    score: Scorer,
    low: torch.Tensor,
    high: torch.Tensor,
    batch_size: int,
    config: CEMConfig,
    noise: torch.Tensor | None = None,
    init_mean: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Maximise ``score`` over the box ``[low, high]`` for ``batch_size`` independent states.

    Args:
        score: maps candidate actions ``[B, S, A]`` to scores ``[B, S]`` (any float dtype).
        low, high: action bounds ``[A]``.
        batch_size: number of states B.
        config: CEM hyper-parameters.
        noise: the standard-normal draws of every round ``[num_iterations, B, S, A]``; drawn round by
            round when ``None``. (``Backend.compiled_target_cem`` draws them eagerly: Inductor's own CPU random
            numbers take 9x as long.)
        init_mean: each state's initial mean ``[B, A]`` in box units (a proposal's action); the box centre
            when ``None``. The search is still the CEM over ``score``; the mean itself (clipped to the box) is the
            first round's first candidate, in place of its first draw, so the result scores at least as high as it.

    Returns:
        ``(best_action [B, A], best_score [B])``: the best candidate scored in any iteration.

    A ``SearchingScorer`` runs this whole loop itself: from ``noise`` where it is given, else from draws of its
    own, seeded from torch's generator (the kernel draws them in parallel, where ``torch.randn`` took 0.17 ms of
    a target on one thread).
    """
    if (isinstance(score, SearchingScorer) and init_mean is None and config.refit == "clipped"
            and config.output == "best"):
        # (the kernel's search starts at the centre and refits to the clipped elites)
        return score.maximize(low, high, config.num_elites, config.init_std, config.std_floor, noise,
                              config.num_iterations, config.num_samples)
    centre, half = (high + low) / 2, (high - low) / 2
    action_dim = low.shape[-1]
    raw = config.refit == "raw"
    last = config.num_iterations if config.output == "mean" else config.num_iterations - 1
    # (addcmul, the explicit std, no refit after the last round and no comparison in the first: at these
    # sizes each op is mostly dispatch overhead, and these are fewer)
    for it in range(config.num_iterations):
        if noise is None:
            draws = torch.randn(batch_size, config.num_samples, action_dim, device=low.device, dtype=low.dtype)
        else:
            draws = noise[it]
        if it == 0 and init_mean is None:  # the initial Gaussian: mean 0 (the box centre), std init_std
            drawn = draws * config.init_std  # [B, S, A], in box units
        elif it == 0:  # mean init_mean, std init_std; init_mean itself is the first candidate
            drawn = torch.add(init_mean.unsqueeze(1), draws, alpha=config.init_std)
            drawn[:, 0] = init_mean
        else:
            drawn = torch.addcmul(mean, std, draws)
        u = drawn.clamp(-1.0, 1.0) if raw else drawn.clamp_(-1.0, 1.0)
        scores = score(torch.addcmul(centre, half, u)).float()  # [B, S]
        elite_scores, elite_idx = scores.topk(config.num_elites, dim=-1)  # [B, E], best first
        index = elite_idx.unsqueeze(-1).expand(-1, -1, action_dim)
        elites = u.gather(1, index)  # [B, E, A]
        if it == 0:
            best_u, best_score = elites[:, 0], elite_scores[:, 0]
        else:
            improved = elite_scores[:, 0] > best_score
            best_u = torch.where(improved.unsqueeze(-1), elites[:, 0], best_u)
            best_score = torch.where(improved, elite_scores[:, 0], best_score)
        if raw:  # (the Gaussian of the draws before their clip: see CEMConfig.refit)
            elites = drawn.gather(1, index)
        if it < last:
            mean = elites.mean(dim=1, keepdim=True)
            std = (elites - mean).square_().mean(dim=1, keepdim=True).sqrt_().clamp_min_(config.std_floor)
    if config.output == "mean":
        action = torch.addcmul(centre, half, mean.squeeze(1).clamp(-1.0, 1.0))
        return action, score(action.unsqueeze(1)).float().squeeze(1)
    return torch.addcmul(centre, half, best_u), best_score


def critic_scorer(critic: nn.Module, observation: torch.Tensor, backend: Backend = REFERENCE) -> Scorer:
    """The CEM scorer of ``critic`` (a network or a TensorDict module) for states ``observation``: the one
    ``backend`` gives it (``fast.Backend.scorer``; the reference's, the critic's own, by default)."""
    return backend.scorer(network_of(critic), observation)


class CEMActor(TensorDictModuleBase):
    """Greedy QT-Opt policy: ``action = CEM argmax_a Q(observation, a)``.

    Args:
        critic: a critic (network or TensorDict module, see ``modules.critic``).
        low, high: action bounds.
        config: CEM hyper-parameters.
        precision: ``auto|fp32|bf16``, the dtype the candidates are scored in where no ``backend`` is given (the
            reference backend's, chosen for the CPU).
        observation_key, action_key: tensordict keys read and written.
        proposal: ``cem.start=proposal``: the network ``observation -> u [A]`` (box units) each state's CEM starts
            at (the target search's, ``modules.search.Proposal``); the trainer sets it once the loss is built.
        backend: what scores the candidates (``fast.Backend``: the run's, ``Backend.from_config``); ``None``: the
            reference in ``precision``'s dtype (``Backend.reference``).
    """

    def __init__(
        self,
        critic: nn.Module,
        low: torch.Tensor,
        high: torch.Tensor,
        config: CEMConfig = CEMConfig(),
        precision: str = "fp32",
        observation_key="observation",
        action_key="action",
        proposal: nn.Module | None = None,
        backend: Backend | None = None,
    ):
        super().__init__()
        self.critic = critic
        self.proposal = proposal
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).flatten())
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).flatten())
        self.config = config
        self.precision = precision
        self.backend = backend if backend is not None else Backend.reference(precision)
        self.in_keys = [observation_key]
        self.out_keys = [action_key]

    @torch.no_grad()
    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Best action for each state of ``observation [*B, obs]``: ``[*B, A]``."""
        batch_shape = observation.shape[:-1]
        flat = observation.reshape(-1, observation.shape[-1])
        init_mean = None
        if self.config.start == "proposal":
            if self.proposal is None:
                raise ValueError("cem.start=proposal starts the acting CEM at the target search's proposal, and "
                                 "this actor has none: use search.kind=proposal (or cem.start=centre)")
            init_mean = self.proposal(flat).to(self.low.dtype)
        action, _ = cem_maximize(
            critic_scorer(self.critic, flat, self.backend), self.low, self.high, flat.shape[0], self.config,
            init_mean=init_mean,
        )
        return action.reshape(*batch_shape, -1)

    def forward(self, tensordict):
        tensordict.set(self.out_keys[0], self.act(tensordict.get(self.in_keys[0])))
        return tensordict
