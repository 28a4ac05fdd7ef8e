"""Critics Q(s, a) for QT-Opt (the *DNN model* block of the paper's Fig. 1).

Every critic follows one contract, whatever its head: ``critic(observation, action)`` returns a
scalar ``state_action_value`` of shape ``[*batch, 1]`` (or ``[*batch, S, 1]`` when the action
carries an extra CEM sample dimension ``S``). The CEM actor only ever sees that scalar.

The first layer of an MLP over ``concat(s, a)`` is ``W_s s + W_a a + b``. Splitting it that way is
exact, and lets the state half be computed once per state and broadcast over the CEM samples:
``embed_state(s)`` returns ``W_s s + b`` and ``value_from_embedding(e, a)`` finishes the pass.

``scorer(s, dtype)`` is what the CEM calls: a closure that scores ``[B, S, A]`` candidates. It casts the
weights once per call (autocast would cast them at every layer of every iteration). In bf16 on an AMX CPU
it is one fused kernel over all layers (``modules.fused``, ``precision.fused``); otherwise in bf16 on CPU
(``_onednn_scorer``) every layer, the head included, is one oneDNN call with its bias and ReLU fused;
the head rounds only ``Q`` minus a per-state reference to bf16, since rounding Q itself would leave 3
significant digits, coarser than the differences between candidate actions once Q is large (steps 0.25
apart at Q = 50). Elsewhere (fp32, CUDA) the state half is broadcast into the first layer and the head
runs in fp32. ``compile_scoring`` (``precision.compile``) compiles the targets' CEM over the oneDNN
scorer, and the generic scorer's element-wise stages.
"""
from __future__ import annotations

import functools
from typing import Callable, Sequence

import torch
from torch import nn
from tensordict.nn import TensorDictModule
from torch.nn import functional as F
from torchrl.modules import NoisyLinear

from qtopt_torchrl.modules.fused import FusedScorer, fused_iqn_applies, fused_iqn_head, fused_scores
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
        self._relu_torso = activation is nn.ReLU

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
        if self._relu_torso and type(self.head) is nn.Linear and observation.dim() == 2 and action.dim() == 2:
            return self._plain_forward(observation, action)  # (QRCritic's and IQNCritic's heads are not)
        return self.value_from_embedding(self.embed_state(observation), action)

    def _plain_forward(self, observation, action):
        """``forward`` of a ReLU critic with a plain linear head over a batch ``[B, obs]``, ``[B, A]``
        (``plain_forward`` over the module's own tensors)."""
        return plain_forward(plain_layers(self), observation, action)[0]

    def scorer(
        self, observation: torch.Tensor, dtype: torch.dtype | None = None
    ) -> Callable[[torch.Tensor], torch.Tensor]:
        """A CEM scorer for states ``observation [B, obs]``: ``actions [B, S, A] -> Q [B, S]`` (fp32).

        Args:
            observation: the states; their half of the first layer is computed here, once.
            dtype: ``None`` for fp32, or a low-precision dtype (bf16) for the action layer and torso.
        """
        return _fast_scorer(self, observation, dtype, self.head.weight, self.head.bias)


def plain_layers(critic: MLPCritic, params=None) -> list[torch.Tensor]:
    """A plain ReLU ``MLPCritic``'s tensors in ``plain_forward``'s order: the state layer's weight and bias,
    the action layer's weight, each torso layer's weight and bias, the head's weight and bias; from
    ``params`` (a TensorDict of the critic's parameters, or of its ``critic_module``'s: theta, theta1, theta2 of
    a loss) where given, else the module's own."""
    if params is None:
        layers = [m for m in critic.torso if type(m) is nn.Linear]
        return [critic.state_layer.weight, critic.state_layer.bias, critic.action_layer.weight,
                *(t for m in layers for t in (m.weight, m.bias)), critic.head.weight, critic.head.bias]
    if "module" in params.keys() and "state_layer" not in params.keys():  # (a TensorDictModule's: critic_module)
        params = params.get("module")
    names = [str(i) for i, m in enumerate(critic.torso) if type(m) is nn.Linear]
    keys = [("state_layer", "weight"), ("state_layer", "bias"), ("action_layer", "weight"),
            *((("torso", n, w) for n in names for w in ("weight", "bias"))), ("head", "weight"), ("head", "bias")]
    return [params[key] for key in keys]


def plain_forward(layers: Sequence[torch.Tensor], observation: torch.Tensor, action: torch.Tensor):
    """Q ``[B, 1]`` of a plain ReLU critic (``plain_layers``) over ``[B, obs]``, ``[B, A]``, with each hidden
    layer's output ``[B, H]`` (what a backward needs): one ``addmm`` per layer, the action half and the
    ReLUs in place. The module chain's dozen calls and separate adds cost as much as its matmuls at the 256
    states a target re-scores (0.208 against 0.188 ms); the arithmetic is the same but for the order of
    one add."""
    state_weight, state_bias, action_weight, *torso, head_weight, head_bias = layers
    x = torch.addmm(state_bias, observation, state_weight.t()).addmm_(action, action_weight.t()).relu_()
    hidden = [x]
    for weight, bias in zip(torso[::2], torso[1::2]):
        x = torch.addmm(bias, x, weight.t()).relu_()
        hidden.append(x)
    return torch.addmm(head_bias, x, head_weight.t()), hidden


def is_plain(critic) -> bool:
    """Whether ``critic`` is a scalar ``MLPCritic`` with ReLUs and a plain linear head (``plain_forward``)."""
    return type(critic) is MLPCritic and critic._relu_torso and type(critic.head) is nn.Linear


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

    def scorer(self, observation, dtype=None):
        weight = self.risk_weights @ self.head.weight  # [H]: the score's head, folded
        bias = self.risk_weights @ self.head.bias
        return _fast_scorer(self, observation, dtype, weight.unsqueeze(0), bias.reshape(1))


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
        """Quantiles from ``hidden [*B, H]`` at ``taus`` (``[T]`` or ``[*B, T]``): ``[*B, T]``.

        With the embedding at the last layer, on CPUs that run the fused kernels (``modules.fused``), this is
        ``fused_iqn_head``: ``Z = (w * h) . relu(W cos + b) + b_head`` with the cosines and the ``[*B, T, H]``
        embedding made in the kernel, a block of rows at a time (torch's version writes and re-reads the cosines
        and four ``[256, 32, 256]`` tensors, 8 MB each, forward and backward). The same quantity and gradients,
        to fp32 precision (``tests/test_fused_kernel.py``)."""
        if self.embedding_layer == "last" and fused_iqn_applies(hidden, taus, self.cosine.weight):
            lead, count = hidden.shape[:-1], taus.shape[-1]
            features = (hidden * self.head.weight[0]).reshape(-1, hidden.shape[-1])  # [B, H]: w * h
            taus = taus.expand(*lead, count).reshape(features.shape[0], count)
            z = fused_iqn_head(features, taus, self.cosine.weight, self.cosine.bias)
            return (z + self.head.bias).view(*lead, count)
        x = hidden.unsqueeze(-2) * self.tau_embedding(taus)  # [*B, T, H]
        return self.head(self.torso[self.split:](x)).squeeze(-1)

    def head_inputs(self, observation: torch.Tensor, action: torch.Tensor) -> tuple:
        """What ``fused_iqn_heads`` takes of the critic's current parameters at ``(s, a)`` ``[B, obs], [B, A]``:
        ``((w * h [B, H], embedding weight, embedding bias), head bias)``, or ``None`` where the kernel does
        not serve this critic there (``quantiles_at``'s conditions)."""
        hidden = self.hidden(observation, action)
        # (the fractions are drawn after this: fp32 on hidden's device without gradient, what hidden stands for)
        if self.embedding_layer != "last" or hidden.dim() != 2 or not fused_iqn_applies(hidden, hidden.detach(), self.cosine.weight):
            return None
        return (hidden * self.head.weight[0], self.cosine.weight, self.cosine.bias), self.head.bias

    def quantiles(self, observation, action, taus=None, num_taus: int = 32):
        """``(z [*B, T], taus)``; ``taus`` default to ``num_taus`` fresh draws of U[0, 1] per sample."""
        hidden = self.hidden(observation, action)
        if taus is None:
            taus = torch.rand(*hidden.shape[:-1], num_taus, device=hidden.device)
        return self.quantiles_at(hidden, taus), taus

    def forward(self, observation, action):
        z = self.quantiles_at(self.hidden(observation, action), self.scoring_taus)
        return z.mean(-1, keepdim=True), z, self.scoring_taus.expand_as(z)

    def scorer(self, observation, dtype=None):
        phi = self.tau_embedding(self.scoring_taus)  # [K, H]
        if self.embedding_layer == "last":  # mean_k w.(h * phi_k) + b = (w * mean_k phi_k).h + b
            weight = self.head.weight * phi.mean(0)
            return _fast_scorer(self, observation, dtype, weight, self.head.bias)

        def finish(x):  # [B, S, H] first hidden -> [B, S, K, H]
            return x.unsqueeze(-2) * phi.to(x.dtype)

        return _per_fraction_scorer(self, observation, dtype, finish)


_COMPILE = {"enabled": False}


def compile_scoring(enabled: bool = True) -> None:
    """``torch.compile`` the CEM where it pays (process-wide switch, ``precision.compile``; it needs a C++
    compiler and compiles once per batch shape):

    - with the bf16 oneDNN scorer, the Bellman targets' CEM and theta1's re-score become one graph
      (``cem.compiled_target_cem``): the element-wise work between the oneDNN calls is fused;
    - on the generic scorer (fp32, CUDA, wide inputs), its element-wise stages are: the first layer (a
      2-6 wide action matmul, the broadcast state half and the ReLU) becomes one pass, and the fp32 head
      a fused reduction.
    """
    _COMPILE["enabled"] = bool(enabled)


def _first_layer_eager(actions, embedding, action_weight):
    """``relu(W_a a + e(s))``: ``[B, S, A], [B, 1, H], [H, A] -> [B, S, H]`` (the add fused in the bmm)."""
    return torch.relu(torch.baddbmm(embedding, actions, action_weight.t().expand(actions.shape[0], -1, -1)))


def _head_eager(x, weight, bias):
    """The one-output fp32 head over (low-precision) features ``[N, H] -> [N]``."""
    return F.linear(x.float(), weight, bias).squeeze(-1)


def _first_layer_fusable(actions, embedding, action_weight):
    return torch.relu(F.linear(actions, action_weight) + embedding)


def _head_fusable(x, weight, bias):
    return (x.float() * weight[0]).sum(-1) + bias


_COMPILED: dict = {}


def _stage(name):
    """The eager stage, or its compiled twin when ``compile_scoring`` is on (eager if compiling fails)."""
    eager = {"first": _first_layer_eager, "head": _head_eager}[name]
    if not _COMPILE["enabled"]:
        return eager
    if name not in _COMPILED:
        fusable = {"first": _first_layer_fusable, "head": _head_fusable}[name]
        _COMPILED[name] = torch.compile(fusable, dynamic=None)
    compiled = _COMPILED[name]

    def run(*args):
        if not _COMPILE["enabled"]:  # compilation failed earlier in this process
            return eager(*args)
        try:
            return compiled(*args)
        except Exception as err:  # no C++ compiler, unsupported backend: stay correct, say it once
            compile_failed("the CEM scorer's stages", err)
            return eager(*args)

    return run


def compile_failed(what: str, err: Exception) -> None:
    """A ``torch.compile`` failure (no C++ compiler, an unsupported backend): say so once and switch
    ``precision.compile`` off for the rest of the process, so every compiled path runs eagerly."""
    import warnings

    warnings.warn(f"precision.compile: compiling {what} failed ({type(err).__name__}); it runs eagerly")
    _COMPILE["enabled"] = False


@functools.cache
def _onednn_works() -> bool:
    """Whether oneDNN's fused linear + bias + ReLU and linear + bias - other (``torch.ops.mkldnn._linear_pointwise``
    and its ``binary`` overload) run in bf16 here."""
    try:
        # Fixed inputs: a probe that drew from the global RNG would shift the CEM's samples of the
        # first scoring call in a process (and break seeded evaluation).
        x = torch.linspace(-1, 1, 32).reshape(4, 8)
        w, b = torch.linspace(-0.5, 0.7, 24).reshape(3, 8), torch.tensor([0.1, -0.2, 0.3])
        other = torch.linspace(-2, 2, 12).reshape(4, 3)
        linear, args = torch.ops.mkldnn._linear_pointwise, (x.bfloat16(), w.bfloat16(), b.bfloat16())
        fused = linear(*args, "relu", [], "")
        subtracted = linear.binary(args[0], other.bfloat16(), *args[1:], "sub")
        close = functools.partial(torch.allclose, atol=0.1, rtol=0.05)
        return close(fused.float(), torch.relu(F.linear(x, w, b))) and close(subtracted.float(), F.linear(x, w, b) - other)
    except (RuntimeError, AttributeError):
        return False


@torch.library.custom_op("qtopt_torchrl::onednn_linear_relu", mutates_args=())
def _traced_linear_relu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``mkldnn._linear_pointwise`` with ReLU, as an opaque op for ``torch.compile``: Inductor's own lowering
    of it wants the weight to be a graph constant, which a trained critic's is not."""
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu", [], "")


@_traced_linear_relu.register_fake
def _(x, weight, bias):
    return x.new_empty((x.shape[0], weight.shape[0]))


@torch.library.custom_op("qtopt_torchrl::onednn_linear_sub", mutates_args=())
def _traced_linear_sub(x: torch.Tensor, other: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``x W^T + b - other`` (``mkldnn._linear_pointwise.binary``), opaque to ``torch.compile`` (no fake
    implementation of its own)."""
    return torch.ops.mkldnn._linear_pointwise.binary(x, other, weight, bias, "sub")


@_traced_linear_sub.register_fake
def _(x, other, weight, bias):
    return x.new_empty((x.shape[0], weight.shape[0]))


def _linear_relu(x, weight, bias):
    """``relu(x W^T + b)`` for 2-d ``x``; one oneDNN call (AMX) on CPU in bf16, a plain pair otherwise."""
    if x.dtype == torch.bfloat16 and x.device.type == "cpu" and _onednn_works():
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu", [], "")
    return torch.relu(F.linear(x, weight, bias))


def _torso_layers(critic, dtype):
    """The torso's ``(weight, bias)`` pairs cast to ``dtype`` (ReLU critics only)."""
    if not all(isinstance(m, (nn.Linear, nn.ReLU)) for m in critic.torso):
        raise NotImplementedError("the fast CEM scorer supports ReLU critics only")
    return [(m.weight.to(dtype), m.bias.to(dtype)) for m in critic.torso if isinstance(m, nn.Linear)]


def _cast_layers(critic, observation, dtype):
    """What a scorer needs, cast to ``dtype`` once per call: the state half of the first layer
    ``[B, 1, H]``, the action weight and the torso's ``(weight, bias)`` pairs."""
    layers = _torso_layers(critic, dtype)
    embedding = critic.embed_state(observation).unsqueeze(-2).to(dtype)
    return embedding, critic.action_layer.weight.to(dtype), layers


# Up to this input width the oneDNN scorer recomputes the state half of the first layer for every
# candidate instead of broadcasting it: in bf16 on AMX the K dimension is processed in tiles of 32, so a
# [s, a] input of 11 (Reacher) or 32 (HalfCheetah) costs one tile pass, 0.4 ms per CEM iteration against
# 1.2-1.8 ms for the broadcast add + ReLU it replaces (``benchmarks/bench_update.py``). Beyond it, the
# recomputation's FLOPs start to matter and the state half is computed once per state.
_CONCAT_MAX_WIDTH = 128


def onednn_scores(critic, observation: torch.Tensor, dtype: torch.dtype | None) -> bool:
    """Whether ``critic``'s CEM scoring of ``observation`` in ``dtype`` runs on ``_onednn_scorer``: bf16 on
    a CPU whose oneDNN runs the fused calls, inputs ``[s, a]`` at most ``_CONCAT_MAX_WIDTH`` wide."""
    return (
        dtype == torch.bfloat16
        and observation.device.type == "cpu"
        and critic.observation_dim + critic.action_dim <= _CONCAT_MAX_WIDTH
        and _onednn_works()
    )


def compiling_enabled() -> bool:
    """Whether ``precision.compile`` is on in this process (``compile_scoring``)."""
    return _COMPILE["enabled"]


def fused_critic(critic) -> bool:
    """Whether ``critic``'s bf16 CPU scoring runs on the fused AMX kernel (``modules.fused``): it is on, it
    runs here, and the critic's padded layers fit it."""
    widths = [m.out_features for m in critic.torso if isinstance(m, nn.Linear)]
    return fused_scores(critic.observation_dim + critic.action_dim, [critic.state_layer.out_features, *widths])


def cpu_bf16_scorer(critic: MLPCritic, observation: torch.Tensor, fused: bool) -> Callable[[torch.Tensor], torch.Tensor]:
    """The bf16 CPU scorer of a scalar critic: the fused kernel where ``fused`` (``fused_critic``), else
    oneDNN's calls (where ``onednn_scores``). What ``compiled_target_cem`` compiles."""
    return _cpu_bf16_scorer(critic, observation, critic.head.weight, critic.head.bias, fused)


def _cpu_bf16_scorer(critic, observation, head_weight, head_bias, fused):
    if not fused:
        return _onednn_scorer(critic, observation, head_weight, head_bias)
    return fused_scorer(plain_layers(critic)[:-2], observation, head_weight, head_bias)


def fused_scorer(layers: Sequence[torch.Tensor], observation: torch.Tensor, head_weight: torch.Tensor,
                 head_bias: torch.Tensor) -> FusedScorer:
    """The fused kernel's scorer of a ReLU critic's tensors (``plain_layers``' order, without the head) and a
    linear head: its first layer is ``[s, a]``'s, the state and action weights side by side."""
    state_weight, state_bias, action_weight, *torso = layers
    return FusedScorer(observation, [torch.cat([state_weight, action_weight], 1), *torso[::2]],
                       [state_bias, *torso[1::2]], head_weight, head_bias)


def _onednn_scorer(critic, observation, head_weight, head_bias):
    """The bf16 CEM scorer on CPU: three oneDNN calls per CEM iteration and no element-wise pass over
    the ``[B * S, H]`` activations.

    - First layer: ``relu([s, a] W^T + b)`` as one fused linear + ReLU over the concatenated input.
    - Torso: fused linear + ReLU per layer.
    - Head: a bf16 output would round Q to 3 significant digits, coarser than the differences between
      candidates once Q is large. So the head subtracts, inside oneDNN's fp32 accumulator (a binary
      post-op), a per-state reference ``c_s`` (the fp32 score of the state's first candidate): what gets
      rounded to bf16 is ``Q - c_s``, of the order of the state's Q spread, not Q. Its weight is split
      into ``hi + lo`` bf16 halves (two output columns), so the weights are as exact as fp32's. The
      error is then about 2^-9 of a state's spread, where an fp32 head over bf16 features has none, at
      half the cost: the fp32 head reads a 2x larger copy of the features.

    Inside ``torch.compile`` (``cem.compiled_target_cem``) the oneDNN calls go through opaque custom ops.
    """
    bf16 = torch.bfloat16
    if torch.compiler.is_compiling():  # (inside ``compiled_target_cem``)
        linear_relu, linear_sub = _traced_linear_relu, _traced_linear_sub
    else:
        pointwise = torch.ops.mkldnn._linear_pointwise
        linear_relu = functools.partial(pointwise, attr="relu", scalars=[], algorithm="")
        linear_sub = functools.partial(pointwise.binary, attr="sub")
    first_weight = torch.cat([critic.state_layer.weight, critic.action_layer.weight], 1).to(bf16)
    first_bias = critic.state_layer.bias.to(bf16)
    layers = _torso_layers(critic, bf16)
    head_weight = head_weight.reshape(1, -1)
    hi = head_weight.to(bf16)
    split_weight = torch.cat([hi, (head_weight - hi.float()).to(bf16)])  # [2, H]: hi + lo = w
    no_bias = split_weight.new_zeros(2)
    states = observation.to(bf16).unsqueeze(1)  # [B, 1, obs]
    offsets: dict[int, torch.Tensor] = {}  # [B, S, 2] per sample count: (c_s, 0), the hi and lo columns' offsets

    def score(actions):
        batch, samples = actions.shape[:2]
        x = torch.cat([states.expand(-1, samples, -1), actions.to(bf16)], -1).view(batch * samples, -1)
        x = linear_relu(x, first_weight, first_bias)
        for weight, bias in layers:
            x = linear_relu(x, weight, bias)
        reference = F.linear(x.view(batch, samples, -1)[:, 0].float(), head_weight).to(bf16)  # [B, 1]
        if samples not in offsets:
            offsets[samples] = x.new_zeros(batch, samples, 2)
        offset = offsets[samples]
        offset[:, :, 0] = reference  # (the lo column's offset stays 0)
        centred = linear_sub(x, offset.view(batch * samples, 2), split_weight, no_bias)
        centred = centred.view(batch, samples, 2)
        # (two strided columns added: a third of the time of a conversion and a sum over the last dim)
        return (centred[..., 0].float() + centred[..., 1]).add_(reference.float() + head_bias)

    return score


def _fast_scorer(critic, observation, dtype, head_weight, head_bias):
    """The CEM scorer shared by the critics whose score is one linear head over the last hidden layer
    (see ``MLPCritic.scorer``): ``actions [B, S, A] -> [B, S]`` in fp32.

    In bf16 on an AMX CPU this is the fused kernel (``modules.fused``); on other CPUs with oneDNN,
    ``_onednn_scorer`` (inputs up to ``_CONCAT_MAX_WIDTH`` wide). Otherwise (fp32, CUDA, wide observations) it
    casts the weights once per call, runs the first layer as one batched ``baddbmm`` with the state half
    as its addend, the torso as fused linear + ReLU and the head in fp32. In-place bf16 ReLU is avoided:
    on CPU it is several times slower than the out-of-place one.
    """
    dtype = dtype or torch.float32
    if dtype == torch.bfloat16 and observation.device.type == "cpu" and fused_critic(critic):
        # (any input width the kernel takes: at 200 wide it scores in 1.9 ms where the generic path takes
        # 4.3, at 382 in 3.4 against 3.9)
        return _cpu_bf16_scorer(critic, observation, head_weight, head_bias, True)
    if onednn_scores(critic, observation, dtype):
        return _cpu_bf16_scorer(critic, observation, head_weight, head_bias, False)
    embedding, action_weight, layers = _cast_layers(critic, observation, dtype)
    first, head = _stage("first"), _stage("head")

    def score(actions):
        batch, samples = actions.shape[:2]
        x = first(actions.to(dtype), embedding, action_weight).reshape(batch * samples, -1)
        for weight, bias in layers:
            x = _linear_relu(x, weight, bias)
        return head(x, head_weight, head_bias).view(batch, samples)

    return score


def _per_fraction_scorer(critic, observation, dtype, after_first):
    """The scorer of an IQN critic whose embedding enters after the first hidden layer: the rest of the
    torso runs once per scoring fraction and the score is the mean over the fractions."""
    dtype = dtype or torch.float32
    embedding, action_weight, layers = _cast_layers(critic, observation, dtype)

    def score(actions):
        x = after_first(_first_layer_eager(actions.to(dtype), embedding, action_weight))  # [B, S, K, H]
        shape = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        for weight, bias in layers:
            x = _linear_relu(x, weight, bias)
        return _head_eager(x, critic.head.weight, critic.head.bias).view(shape).mean(-1)

    return score
