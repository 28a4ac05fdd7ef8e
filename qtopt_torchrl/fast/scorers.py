"""The CEM's fast scorers: the first of the two seams of ``qtopt_torchrl.fast``, reached through a run's backend
(``fast.backend.Backend.scorer``, which ``fast_scorer`` here serves).

A scorer of a critic for states ``observation [B, obs]`` maps candidate actions ``[B, S, A]`` to scores
``[B, S]`` in fp32 (``modules.cem.cem_maximize`` maximises it). ``fast_scorer(critic, observation, backend)`` reads
what the critic says about its score (``score_head``: the score as one linear map of the last hidden
features, see ``modules.critic``) and its layers, then what the backend chose (``Backend.scoring``, ``dtype``,
``onednn``, ``compile``: from ``precision.*`` and the hardware, once):

- a ReLU torso with a linear score head, bf16 on an AMX CPU (``scoring="fused"``): the fused kernel
  (``fast.kernel``), which also runs the whole CEM (``FusedScorer.maximize``);
- the same in bf16 on other CPUs whose oneDNN runs the fused calls (``scoring="onednn"``, and where the kernel does
  not fit the critic): ``_onednn_scorer``, every layer one oneDNN call with its bias and ReLU fused. Its head rounds
  only ``Q`` minus a per-state reference to bf16, since rounding Q itself would leave 3 significant digits, coarser
  than the differences between candidate actions once Q is large (steps 0.25 apart at Q = 50);
- the same elsewhere (``scoring="generic"``: fp32, CUDA, wide observations): ``_broadcast_scorer``, the state half
  broadcast into the first layer and the head in fp32, the weights cast once per call (autocast would cast them at
  every layer of every iteration);
- an IQN critic whose embedding enters after the first layer: ``_per_fraction_scorer``;
- any other critic: ``None`` (the backend then takes the critic's own plain-PyTorch scorer,
  ``modules.critic.module_scorer``).

``Backend.compile`` (``precision.compile``) compiles the targets' CEM over the oneDNN scorer
(``compiled_target_cem``) and the broadcast scorer's element-wise stages.
"""
from __future__ import annotations

import functools
from typing import Callable, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from qtopt_torchrl.fast.kernel import FusedScorer, cpu_flags, fused_scores
from qtopt_torchrl.fast.plain import plain_layers, relu_mlp

Scorer = Callable[[torch.Tensor], torch.Tensor]  # actions [B, S, A] -> scores [B, S]


def scoring_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The dtype of CEM scoring for ``precision.cem``: ``None`` for fp32, ``torch.bfloat16`` for bf16.

    ``auto`` picks bf16 where the hardware runs it natively (CUDA with bf16, or a CPU with AMX or
    AVX-512 BF16) and fp32 elsewhere.
    """
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if precision != "auto":
        raise ValueError(f"precision.cem must be one of auto, fp32, bf16; got {precision!r}")
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    return torch.bfloat16 if cpu_flags() & {"amx_bf16", "avx512_bf16"} else None


def fast_scorer(critic: nn.Module, observation: torch.Tensor, backend) -> Scorer | None:
    """The fast CEM scorer of ``critic`` (a critic network) for states ``observation [B, obs]`` under ``backend`` (a
    fast ``fast.backend.Backend``): the fastest path the critic's score head and layers allow there (see the module's
    docstring), or ``None`` where none does (the critic's own scorer then scores it)."""
    trunk = getattr(critic, "state_trunk", None)
    if trunk is not None:  # (LateActionCritic: its action head's fast path over the trunk's features)
        return fast_scorer(critic.action_head, trunk(observation), backend)
    head = critic.score_head() if hasattr(critic, "score_head") else None
    if head is not None and relu_mlp(critic):
        return _linear_head_scorer(critic, observation, backend, *head)
    if getattr(critic, "embedding_layer", None) == "first" and relu_mlp(critic):  # (IQNCritic's)
        return _per_fraction_scorer(critic, observation, backend, critic.tau_embedding(critic.scoring_taus))
    return None


def _first_layer_eager(actions, embedding, action_weight):
    """``relu(W_a a + e(s))``: ``[B, S, A], [B, 1, H], [H, A] -> [B, S, H]`` (the add fused in the bmm; the fp32
    ReLU in place, the same values without a second ``[B, S, H]`` block)."""
    x = torch.baddbmm(embedding, actions, action_weight.t().expand(actions.shape[0], -1, -1))
    return _relu(x)


def _relu(x):
    """ReLU, in place in fp32 (in bf16 on CPU the in-place one is several times slower than the out-of-place)."""
    return x.relu_() if x.dtype == torch.float32 else torch.relu(x)


def _head_eager(x, weight, bias):
    """The one-output fp32 head over (low-precision) features ``[N, H] -> [N]``."""
    return F.linear(x.float(), weight, bias).squeeze(-1)


def _first_layer_fusable(actions, embedding, action_weight):
    return torch.relu(F.linear(actions, action_weight) + embedding)


def _head_fusable(x, weight, bias):
    return (x.float() * weight[0]).sum(-1) + bias


_COMPILED: dict = {}


def _stage(name, backend):
    """The eager stage, or its compiled twin where ``backend`` compiles (``Backend.compiling``; eager once compiling
    failed)."""
    eager = {"first": _first_layer_eager, "head": _head_eager}[name]
    if not backend.compiling:
        return eager
    if name not in _COMPILED:
        fusable = {"first": _first_layer_fusable, "head": _head_fusable}[name]
        _COMPILED[name] = torch.compile(fusable, dynamic=None)
    compiled = _COMPILED[name]

    def run(*args):
        if not backend.compiling:  # compilation failed earlier
            return eager(*args)
        try:
            return compiled(*args)
        except Exception as err:  # no C++ compiler, unsupported backend: stay correct, say it once
            backend.compile_failed("the CEM scorer's stages", err)
            return eager(*args)

    return run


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


def onednn_works() -> bool:
    """Whether oneDNN's fused bf16 calls run here (``_onednn_works``, probed once): what ``Backend.choose`` reads."""
    return _onednn_works()


def _linear_relu(x, weight, bias, onednn: bool):
    """``relu(x W^T + b)`` for 2-d ``x``; one oneDNN call (AMX) on CPU in bf16 where ``onednn`` (the backend's: they
    run here), a plain pair otherwise."""
    if onednn and x.dtype == torch.bfloat16 and x.device.type == "cpu":
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu", [], "")
    return _relu(F.linear(x, weight, bias))


def _torso_layers(critic, dtype):
    """The torso's ``(weight, bias)`` pairs cast to ``dtype`` (of a ``relu_mlp`` critic)."""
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


def onednn_scores(critic, observation: torch.Tensor, backend) -> bool:
    """Whether ``critic``'s CEM scoring of ``observation`` under ``backend`` runs on ``_onednn_scorer``: its scoring is
    the kernel's or oneDNN's (``Backend.scoring``), in bf16 on a CPU whose oneDNN runs the fused calls
    (``Backend.onednn``), inputs ``[s, a]`` at most ``_CONCAT_MAX_WIDTH`` wide."""
    return (
        backend.scoring in ("fused", "onednn")
        and backend.onednn
        and observation.device.type == "cpu"
        and critic.observation_dim + critic.action_dim <= _CONCAT_MAX_WIDTH
    )


def kernel_fits(critic) -> bool:
    """Whether the fused AMX kernel (``fast.kernel``) takes ``critic`` (a ``relu_mlp``): it runs here and the
    critic's padded layers fit it. (Whether a run scores on it is its backend's: ``Backend.scoring == "fused"``.)"""
    widths = [m.out_features for m in critic.torso if isinstance(m, nn.Linear)]
    return fused_scores(critic.observation_dim + critic.action_dim, [critic.state_layer.out_features, *widths])


def kernel_scores(critic, observation: torch.Tensor, backend) -> bool:
    """Whether ``critic``'s CEM scoring of ``observation`` under ``backend`` runs on the fused kernel: the backend
    scores on it (bf16 on an AMX CPU, ``precision.fused``), the states are on the CPU and it fits the critic."""
    return backend.scoring == "fused" and observation.device.type == "cpu" and kernel_fits(critic)


def cpu_bf16_scorer(critic: nn.Module, observation: torch.Tensor, fused: bool) -> Callable[[torch.Tensor], torch.Tensor]:
    """The bf16 CPU scorer of a scalar critic: the fused kernel where ``fused`` (``kernel_scores``), else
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

    Inside ``torch.compile`` (``compiled_target_cem``) the oneDNN calls go through opaque custom ops.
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


def _linear_head_scorer(critic, observation, backend, head_weight, head_bias):
    """The scorer of a ReLU critic whose score is one linear head ``head_weight [1, H]``, ``head_bias [1]`` over its
    last hidden layer: ``actions [B, S, A] -> [B, S]`` in fp32.

    In bf16 on an AMX CPU this is the fused kernel (``fast.kernel``); on other CPUs with oneDNN,
    ``_onednn_scorer`` (inputs up to ``_CONCAT_MAX_WIDTH`` wide); otherwise (fp32, CUDA, wide observations)
    ``_broadcast_scorer``.
    """
    if kernel_scores(critic, observation, backend):
        # (any input width the kernel takes: at 200 wide it scores in 1.9 ms where the generic path takes
        # 4.3, at 382 in 3.4 against 3.9)
        return _cpu_bf16_scorer(critic, observation, head_weight, head_bias, True)
    if onednn_scores(critic, observation, backend):
        return _cpu_bf16_scorer(critic, observation, head_weight, head_bias, False)
    return _broadcast_scorer(critic, observation, backend, head_weight, head_bias)


def _broadcast_scorer(critic, observation, backend, head_weight, head_bias):
    """The weights cast to the backend's dtype once per call, the first layer as one batched ``baddbmm`` with the
    state half as its addend, the torso as fused linear + ReLU and the head in fp32. The fp32 ReLUs run in place
    (``_relu``); in-place bf16 ReLU is avoided: on CPU it is several times slower than the out-of-place one."""
    dtype, onednn = backend.dtype or torch.float32, backend.onednn
    embedding, action_weight, layers = _cast_layers(critic, observation, dtype)
    first, head = _stage("first", backend), _stage("head", backend)

    def score(actions):
        batch, samples = actions.shape[:2]
        x = first(actions.to(dtype), embedding, action_weight).reshape(batch * samples, -1)
        for weight, bias in layers:
            x = _linear_relu(x, weight, bias, onednn)
        return head(x, head_weight, head_bias).view(batch, samples)

    return score


def _per_fraction_scorer(critic, observation, backend, phi):
    """The scorer of an IQN critic whose embedding ``phi [K, H]`` (of its scoring fractions) multiplies the first
    hidden layer: the rest of the torso runs once per scoring fraction and the score is the mean over them."""
    dtype, onednn = backend.dtype or torch.float32, backend.onednn
    embedding, action_weight, layers = _cast_layers(critic, observation, dtype)

    def score(actions):
        x = _first_layer_eager(actions.to(dtype), embedding, action_weight)  # [B, S, H]
        x = x.unsqueeze(-2) * phi.to(x.dtype)  # [B, S, K, H]
        shape = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        for weight, bias in layers:
            x = _linear_relu(x, weight, bias, onednn)
        return _head_eager(x, critic.head.weight, critic.head.bias).view(shape).mean(-1)

    return score


_COMPILED_CEM: dict = {}  # "fn": the compiled CEM, built at its first use


def compiled_target_cem(
    network: nn.Module, observation: torch.Tensor, backend, low: torch.Tensor,
    high: torch.Tensor, config, search,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The CEM's best actions ``[B, A]`` for the Bellman targets and their fp32 values under ``network``
    ``[B]``, from one compiled graph of ``search`` (``modules.cem.cem_maximize``) with ``config``. ``None`` where it
    does not apply: it needs a backend that compiles (``Backend.compiling``: ``precision.compile``) and a critic the
    oneDNN bf16 scorer serves (a scalar ReLU critic with a plain linear head, bf16 on an AMX / AVX512-BF16 CPU), and
    none where the fused kernel runs the whole CEM: there it would only add the graph's overhead and eager draws
    (192.3 against 207.5 updates/s, ``bench_update.py``, session 6).

    ``torch.compile`` fuses the CEM's sampling, elite refits and the scorer's input and head arithmetic
    between the three oneDNN calls of each round (opaque custom ops), and theta1's fp32 re-score. At
    paper settings that is 1.5% (Reacher sizes) to 6% (HalfCheetah) more updates/s (``bench_update.py``,
    session 4). It compiles once per batch shape (about 6 s); the random draws stay eager, so the samples
    are those of the eager CEM.
    """
    if (
        not backend.compiling
        or getattr(network, "distributional", True)
        or type(getattr(network, "head", None)) is not nn.Linear
        or not relu_mlp(network)
        or not onednn_scores(network, observation, backend)
        or kernel_scores(network, observation, backend)
    ):
        return None
    if "fn" not in _COMPILED_CEM:
        def target_cem(network, observation, low, high, config, noise):
            scorer = cpu_bf16_scorer(network, observation, False)
            action = search(scorer, low, high, observation.shape[0], config, noise)[0]
            return action, network(observation, action).squeeze(-1)

        _COMPILED_CEM["fn"] = torch.compile(target_cem, fullgraph=True, dynamic=False)
    shape = (config.num_iterations, observation.shape[0], config.num_samples, low.shape[-1])
    noise = torch.randn(shape, device=low.device, dtype=low.dtype)
    try:
        return _COMPILED_CEM["fn"](network, observation, low, high, config, noise)
    except Exception as err:  # no C++ compiler, an unsupported torch: stay correct, say it once
        backend.compile_failed("the target CEM", err)
        return None
