"""Critics Q(s, a) for QT-Opt (the *DNN model* block of the paper's Fig. 1).

Every critic follows one contract, whatever its head: ``critic(observation, action)`` returns a
scalar ``state_action_value`` of shape ``[*batch, 1]`` (or ``[*batch, S, 1]`` when the action
carries an extra CEM sample dimension ``S``). The CEM actor only ever sees that scalar.

The first layer of an MLP over ``concat(s, a)`` is ``W_s s + W_a a + b``. Splitting it that way is
exact, and lets the state half be computed once per state and broadcast over the CEM samples:
``embed_state(s)`` returns ``W_s s + b`` and ``value_from_embedding(e, a)`` finishes the pass.

What the CEM scores is read off the same pass: ``score_head()`` says whether the score is one linear map
``w . h + b`` of the last hidden features ``h = features(embed_state(s), a)`` (a scalar critic's head, a QR
critic's risk-weighted quantiles, an IQN critic's mean over its scoring fractions with the embedding at the
last layer) and gives ``(w [1, H], b [1])``. That is all a fast backend (``qtopt_torchrl.fast.Backend.scorer``)
needs to score a critic with its fast paths (the fused kernel, oneDNN's calls); ``scorer(s, dtype)`` is the
plain-PyTorch scorer it falls back to for a critic it cannot take (``LayerNormCritic``'s, any new torso), and the
reference backend's (``module_scorer``: a critic's own scorer, else its forward). A new critic writes neither: it
gets the fast paths where its head is linear over a ReLU torso, this one otherwise.
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import nn
from tensordict.nn import TensorDictModule
from torch.nn import functional as F

from qtopt_torchrl.modules.noisy import FactorisedNoisyLinear


class MLPCritic(nn.Module):
    """Scalar critic ``Q(s, a)``: an MLP over ``(observation, action)`` with a split first layer.

    Args:
        observation_dim: size of the flat observation vector.
        action_dim: size of the flat action vector.
        hidden_sizes: widths of the hidden layers (QT-Opt-sized default: 256, 256).
        activation: activation class between layers.
        noisy_sigma: if set, the last layer is a factorised-Gaussian ``NoisyLinear`` (TorchRL's, with
            Fortunato et al.'s initialisation: ``modules.noisy``) of this ``sigma_0``, weights' and bias's
            std ``sigma_0 / sqrt(in_features)`` (the paper's noisy nets: 0.01 on-policy, 0.05 mixed). Its noise is on under
            ``ExplorationType.RANDOM`` (acting, loss) and off under ``DETERMINISTIC`` (evaluation).
    """

    distributional = False

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        activation: type[nn.Module] = nn.ReLU,
        noisy_sigma: float | None = None,
    ):
        super().__init__()
        hidden_sizes = list(hidden_sizes)
        if not hidden_sizes or min(hidden_sizes) <= 0:
            raise ValueError(f"critic hidden sizes must be positive, got {hidden_sizes}")
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.state_layer = nn.Linear(observation_dim, hidden_sizes[0])
        self.action_layer = nn.Linear(action_dim, hidden_sizes[0], bias=False)
        layers: list[nn.Module] = [activation()]
        for n_in, n_out in zip(hidden_sizes[:-1], hidden_sizes[1:]):
            layers += [nn.Linear(n_in, n_out), activation()]
        self.torso = nn.Sequential(*layers)
        if noisy_sigma is None:
            self.head = nn.Linear(hidden_sizes[-1], 1)
        else:
            self.head = FactorisedNoisyLinear(hidden_sizes[-1], 1, std_init=noisy_sigma)

    def embed_state(self, observation: torch.Tensor) -> torch.Tensor:
        """State half of the first layer: ``[*B, obs] -> [*B, H]``."""
        return self.state_layer(observation)

    def features(self, state_embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Last hidden features. ``state_embedding [*B, H]``, ``action [*B, A]`` or ``[*B, S, A]``."""
        if action.dim() == state_embedding.dim() + 1:  # CEM samples: broadcast the state half
            state_embedding = state_embedding.unsqueeze(-2)
        return self.torso(state_embedding + self.action_layer(action))

    def value_from_embedding(self, state_embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``Q`` from a precomputed state embedding: ``[*B, (S,) 1]``."""
        return self.head(self.features(state_embedding, action))

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.value_from_embedding(self.embed_state(observation), action)

    def score_head(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The CEM's score as one linear map of ``features``: ``(weight [1, H], bias [1])`` (here the head's), or
        ``None`` where the score is not one (see the module's docstring)."""
        return self.head.weight, self.head.bias

    def scorer(
        self, observation: torch.Tensor, dtype: torch.dtype | None = None
    ) -> Callable[[torch.Tensor], torch.Tensor]:
        """The plain-PyTorch CEM scorer for states ``observation [B, obs]``: ``actions [B, S, A] -> Q [B, S]`` (fp32),
        the state half computed once. With ``dtype`` bf16 on CPU the features run under autocast (oneDNN, AMX where
        present) and the score head in fp32, since a bf16 Q would keep 3 significant digits; otherwise all in fp32.
        (The CEM takes its backend's scorer, ``fast.Backend.scorer``: this one where it is the reference or no fast path
        fits.)"""
        head = self.score_head()
        if head is None:  # (a score that is not linear in the features: the module's own value)
            return lambda actions: _value(self(observation, actions)).squeeze(-1)
        embedding = self.embed_state(observation)
        low_precision = dtype == torch.bfloat16 and observation.device.type == "cpu"

        def score(actions):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=low_precision):
                features = self.features(embedding, actions)
            return F.linear(features.float(), *head).squeeze(-1)

        return score


def _value(out) -> torch.Tensor:
    """The ``state_action_value`` of a critic's output (a distributional critic's comes first)."""
    return out[0] if isinstance(out, tuple) else out


def module_scorer(critic: nn.Module, observation: torch.Tensor,
                  dtype: torch.dtype | None = None) -> Callable[[torch.Tensor], torch.Tensor]:
    """The plain-PyTorch CEM scorer of any critic network for states ``observation [B, obs]``: its own ``scorer``
    (``MLPCritic.scorer``, in ``dtype``) where it has one, else its forward's ``state_action_value``, ``actions
    [B, S, A] -> [B, S]``. The reference backend's scorer, and a fast backend's for a critic no fast path fits."""
    if hasattr(critic, "scorer"):
        return critic.scorer(observation, dtype)
    return lambda actions: _value(critic(observation, actions)).squeeze(-1)


def critic_module(
    network: nn.Module,
    observation_key="observation",
    action_key="action",
    value_key="state_action_value",
) -> TensorDictModule:
    """The critic as a TensorDict module: ``(observation, action) -> state_action_value`` (and, for
    distributional critics, ``quantiles`` and their ``quantile_taus``)."""
    out_keys = [value_key, "quantiles", "quantile_taus"] if network.distributional else [value_key]
    return TensorDictModule(network, in_keys=[observation_key, action_key], out_keys=out_keys)


def network_of(critic: nn.Module) -> nn.Module:
    """The tensor-level network of a critic (unwraps a ``TensorDictModule``)."""
    return critic.module if isinstance(critic, TensorDictModule) else critic


def midpoint_taus(n: int, device=None) -> torch.Tensor:
    """The fixed fractions ``tau_i = (2i + 1) / (2n)``, ``[n]``."""
    return (torch.arange(n, device=device, dtype=torch.float32) * 2 + 1) / (2 * n)


class QRCritic(MLPCritic):
    """Q2R-Opt's critic (QR-DQN head): N quantiles of Z(s, a) at the fixed midpoints ``tau_i``.

    ``state_action_value`` is the risk-weighted mean of the quantiles (``modules.risk``); since the
    head is linear, scoring folds the weights into it and costs what the scalar critic costs.

    Args:
        observation_dim, action_dim, hidden_sizes, noisy_sigma: as ``MLPCritic``.
        num_quantiles: N (Q2-Opt: 100).
        risk, risk_eta: distortion of the score (``neutral``: the mean, the paper's choice).
    """

    distributional = True

    def __init__(self, observation_dim, action_dim, hidden_sizes=(256, 256), num_quantiles: int = 100,
                 risk: str = "neutral", risk_eta: float = 0.0, noisy_sigma: float | None = None):
        from qtopt_torchrl.modules.risk import check_risk, quantile_weights

        check_risk(risk, risk_eta)
        super().__init__(observation_dim, action_dim, hidden_sizes, noisy_sigma=noisy_sigma)
        width = self.head.in_features
        self.head = nn.Linear(width, num_quantiles) if noisy_sigma is None else FactorisedNoisyLinear(
            width, num_quantiles, std_init=noisy_sigma
        )
        self.num_quantiles = num_quantiles
        self.register_buffer("taus", midpoint_taus(num_quantiles))
        self.register_buffer("risk_weights", quantile_weights(num_quantiles, risk, risk_eta))

    def quantiles(self, observation, action, taus=None, num_taus=None):
        """``(z [*B, (S,) N], taus [N])``; the fractions are fixed (``taus``/``num_taus`` are ignored)."""
        features = self.features(self.embed_state(observation), action)
        return self.head(features), self.taus

    def forward(self, observation, action):
        z, taus = self.quantiles(observation, action)
        return (z * self.risk_weights).sum(-1, keepdim=True), z, taus.expand_as(z)

    def score_head(self):
        """The risk-weighted mean of the quantiles, folded into one head: ``(w^T W [1, H], w^T b [1])``."""
        return (self.risk_weights @ self.head.weight).unsqueeze(0), (self.risk_weights @ self.head.bias).reshape(1)


class IQNCritic(MLPCritic):
    """Q2F-Opt's critic (IQN head): quantiles of Z(s, a) at any fractions ``tau``.

    The cosine embedding ``phi_j(tau) = ReLU(sum_{i<n} cos(pi i tau) w_ij + b_j)`` (n = 64) multiplies
    the state-action features element-wise, at one of two places (``embedding_layer``):

    - ``last`` (default): the last hidden layer, right before the linear head, so
      ``Z(s, a; tau) = w . (h(s, a) * phi(tau)) + b``. The torso runs once per (s, a) whatever the number
      of fractions, and the CEM's score, the mean over ``num_scoring_taus`` fixed (risk-distorted)
      fractions, folds exactly into one head vector ``w * mean_k phi(tau_k)``: scoring costs what the
      scalar critic's costs, so K can be Q2-Opt's 32.
    - ``first``: the first hidden layer, as IQN's torso/head split puts it in front of a hidden layer; the
      rest of the torso then runs once per fraction and the CEM pays K times the scalar critic's cost.

    Args:
        observation_dim, action_dim, hidden_sizes, noisy_sigma: as ``MLPCritic``.
        num_cosines: n of the embedding (IQN: 64).
        num_scoring_taus: K midpoint fractions of the CEM's score (Q2-Opt: 32).
        risk, risk_eta: distortion of the scoring fractions.
        embedding_layer: ``last`` or ``first`` hidden layer (``first`` needs at least 2 hidden layers).
    """

    distributional = True

    def __init__(self, observation_dim, action_dim, hidden_sizes=(256, 256), num_cosines: int = 64,
                 num_scoring_taus: int = 32, risk: str = "neutral", risk_eta: float = 0.0,
                 noisy_sigma: float | None = None, embedding_layer: str = "last"):
        from qtopt_torchrl.modules.risk import check_risk, distort

        check_risk(risk, risk_eta)
        if embedding_layer not in ("first", "last"):
            raise ValueError(f"the IQN embedding_layer must be first or last, got {embedding_layer!r}")
        if embedding_layer == "first" and len(hidden_sizes) < 2:
            raise ValueError("an IQN critic with embedding_layer=first needs at least 2 hidden layers")
        super().__init__(observation_dim, action_dim, hidden_sizes, noisy_sigma=noisy_sigma)
        self.embedding_layer = embedding_layer
        # torso = [act, Linear, act, ...]: the embedding enters after torso[:split]
        self.split = 1 if embedding_layer == "first" else len(self.torso)
        width = hidden_sizes[0] if embedding_layer == "first" else hidden_sizes[-1]
        self.cosine = nn.Linear(num_cosines, width)
        self.register_buffer("cosine_i", torch.arange(num_cosines, dtype=torch.float32))
        self.register_buffer("scoring_taus", distort(midpoint_taus(num_scoring_taus), risk, risk_eta))

    def tau_embedding(self, taus: torch.Tensor) -> torch.Tensor:
        """``phi(tau)``: ``[..., T] -> [..., T, H]``."""
        return F.relu(self.cosine(torch.cos(torch.pi * taus.unsqueeze(-1) * self.cosine_i)))

    def hidden(self, observation, action):
        """The state-action features the embedding multiplies: ``[*B, (S,) H]``."""
        embedding = self.embed_state(observation)
        if action.dim() == embedding.dim() + 1:
            embedding = embedding.unsqueeze(-2)
        return self.torso[: self.split](embedding + self.action_layer(action))

    def quantiles_at(self, hidden: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """Quantiles from ``hidden [*B, H]`` at ``taus`` (``[T]`` or ``[*B, T]``): ``[*B, T]``. (With the embedding at
        the last layer a fast backend computes them in the fused kernel, where it runs: ``fast.quantile``.)"""
        x = hidden.unsqueeze(-2) * self.tau_embedding(taus)  # [*B, T, H]
        return self.head(self.torso[self.split:](x)).squeeze(-1)

    def quantiles(self, observation, action, taus=None, num_taus: int = 32):
        """``(z [*B, T], taus)``; ``taus`` default to ``num_taus`` fresh draws of U[0, 1] per sample."""
        hidden = self.hidden(observation, action)
        if taus is None:
            taus = torch.rand(*hidden.shape[:-1], num_taus, device=hidden.device)
        return self.quantiles_at(hidden, taus), taus

    def forward(self, observation, action):
        z = self.quantiles_at(self.hidden(observation, action), self.scoring_taus)
        return z.mean(-1, keepdim=True), z, self.scoring_taus.expand_as(z)

    def score_head(self):
        """With the embedding at the last layer, the mean over the K scoring fractions folds into one head:
        ``mean_k w.(h * phi_k) + b = (w * mean_k phi_k).h + b``; ``None`` with it at the first layer (the rest of
        the torso then runs once per fraction)."""
        if self.embedding_layer != "last":
            return None
        return self.head.weight * self.tau_embedding(self.scoring_taus).mean(0), self.head.bias


class LateActionCritic(nn.Module):
    """Scalar critic ``Q(s, a)`` whose action enters at a later hidden layer: a ReLU trunk over the state alone, then
    an ``MLPCritic`` over (the trunk's features, the action). DDPG's critic (Lillicrap et al. 2016: the actions "were
    not included until the 2nd hidden layer of Q").

    What it buys is the max over actions: the trunk runs once per state, so a candidate action costs only the
    head's layers from the action's entry on. At ``hidden_sizes=(256, 256)`` and ``action_layer=1`` (the action
    enters the second layer) a candidate costs ``A * 256 + 256`` multiply-adds against the first-layer critic's
    ``A * 256 + 256 * 256 + 256``: about 60x fewer for Reacher's A = 2, with the same layers, parameters and update
    cost. The price is how the critic may depend on the action: one ReLU layer of it, given the state's features.

    Its scorer is its head's over the trunk's features, so a fast backend scores it on the head's fast paths
    (``fast.scorers.fast_scorer``).

    Args:
        observation_dim, action_dim, noisy_sigma: as ``MLPCritic`` (the noisy layer is the head's last).
        hidden_sizes: the widths of every hidden layer, the trunk's first.
        action_layer: the hidden layer the action enters, counted from 0 (0 is ``MLPCritic``'s first layer; it must
            leave the head at least one hidden layer).
    """

    distributional = False

    def __init__(self, observation_dim: int, action_dim: int, hidden_sizes: Sequence[int] = (256, 256),
                 noisy_sigma: float | None = None, action_layer: int = 1):
        super().__init__()
        hidden_sizes = list(hidden_sizes)
        if not hidden_sizes or min(hidden_sizes) <= 0:
            raise ValueError(f"critic hidden sizes must be positive, got {hidden_sizes}")
        if not 1 <= action_layer < len(hidden_sizes):
            raise ValueError(f"agent.action_layer={action_layer} must be between 1 and {len(hidden_sizes) - 1} for "
                             f"hidden_sizes={hidden_sizes} (0 is agent.critic=mlp; the head needs a hidden layer)")
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        layers: list[nn.Module] = []
        for n_in, n_out in zip([observation_dim, *hidden_sizes[: action_layer - 1]], hidden_sizes[:action_layer]):
            layers += [nn.Linear(n_in, n_out), nn.ReLU()]
        self.state_trunk = nn.Sequential(*layers)
        self.action_head = MLPCritic(hidden_sizes[action_layer - 1], action_dim, hidden_sizes[action_layer:],
                                     noisy_sigma=noisy_sigma)

    def embed_state(self, observation: torch.Tensor) -> torch.Tensor:
        """The trunk, then the state half of the action head's first layer: ``[*B, obs] -> [*B, H]``."""
        return self.action_head.embed_state(self.state_trunk(observation))

    def features(self, state_embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.action_head.features(state_embedding, action)

    def value_from_embedding(self, state_embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.action_head.value_from_embedding(state_embedding, action)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.action_head(self.state_trunk(observation), action)

    def score_head(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        return self.action_head.score_head()

    def scorer(self, observation: torch.Tensor, dtype: torch.dtype | None = None):
        """The action head's plain-PyTorch scorer over the trunk's features (computed once per state)."""
        return self.action_head.scorer(self.state_trunk(observation), dtype)
