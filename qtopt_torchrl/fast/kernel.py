"""The CEM's bf16 scoring pass, and the whole CEM, as fused AMX kernels (``fused_mlp.c``), on CPUs with
AMX-BF16.

oneDNN runs a ReLU MLP a layer at a time: at paper sizes (256 states x 64 candidates, 256x256 critic) each
layer writes its ``[16384, 256]`` bf16 activations, 8 MB, to memory and the next layer reads them back, so
a scoring pass is bound by memory traffic as much as by AMX (1.7 ms, session 4). The kernel instead takes
32 candidates through every layer and the head before it moves on: activations never leave the core's
L1 / L2 (0.9 ms a pass with its set-up, against 2.1). The head is fp32 over the last layer's fp32 outputs, so Q is not rounded to bf16 at all
(the oneDNN scorer needs a per-state reference for that). The first layer, for actions of up to 4 dimensions
(``vector_first_layer``), is fp32 vector arithmetic with its state half computed once per state, where AMX's
tile products over ``[s, a]`` would cost a 32-wide input's (0.85 against 0.91 ms a pass at Reacher sizes). What
is rounded to bf16 is then the other layers' weights and the hidden activations between layers (the first
layer's outputs included); with the tile products' first layer, also the ``[s, a]`` input and its weights,
as the oneDNN scorer rounds them.

``FusedScorer.maximize`` goes one step further: the CEM of ``cem.cem_maximize`` for each state on one thread
(drawing its normals, unless draws are given, sampling, clipping, scoring, top-k, refit), so the dozen small
torch ops per round between the scoring passes (top-k alone took 180 µs a round) are gone: 2.1 ms for the
targets' CEM, against 2.7 with the kernel's scoring inside the torch loop and 4.8 for oneDNN's
(``bench_cem.py``, session 6).

The kernel is C with AMX intrinsics, compiled with the system C compiler (``$CC``, else ``cc``) at first use
and cached under ``$XDG_CACHE_HOME/qtopt_torchrl`` (about a second, once per machine and source version).
Where the CPU lacks AMX, no compiler is found or the build fails, ``available`` is false and the CEM
uses the oneDNN scorer; a failed build or a kernel that disagrees with the fp32 reference on a probe says
so once. ``precision.fused=false`` turns it off: ``fast.backend.Backend.choose`` then leaves it out of the run's
backend (``Backend.fused``), and nothing here runs.

Layouts (the AMX B operand holds pairs of consecutive K entries together, "VNNI"), packed per call by the
kernel's ``qt_pack`` (one pass, where torch's pad / cast / transpose took a dozen ops and 0.1 ms):
- layer weight ``[N, K]`` -> its B tiles, ``N_pad * K_pad`` bf16, K and N zero-padded to multiples of 32 (a
  padded unit has zero weights and bias, so it outputs ReLU(0) = 0 and changes nothing downstream). Each
  tile is 1 KB of consecutive memory, in the order the kernel reads them (``fused_mlp.c: qt_pack``): 7% faster
  passes than tiles whose 16 rows lay a packed row (1 KB) apart;
- layer bias ``[N]`` -> ``[N_pad]`` fp32 (an accumulator tile starts from it in all 16 rows);
- head ``[H]`` -> ``[H_pad]`` fp32; the head bias a one-element fp32 tensor.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Callable, Sequence

import torch
from torch.nn import functional as F

_SOURCE = Path(__file__).with_name("fused_mlp.c")
_FLAGS = ("-O3", "-shared", "-fPIC", "-fopenmp", "-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512dq", "-mavx512bf16",
          "-mamx-tile", "-mamx-bf16")
_ALIGN = 32  # tile width in bf16 K entries and in fp32 output columns


def available() -> bool:
    """Whether the kernels run here: an AMX-BF16 CPU, and the kernel built and passed its probe (built at the first
    call, cached after). What ``fast.backend.Backend.choose`` reads; whether a run uses them is its backend's
    (``Backend.fused``: ``precision.fused`` and this)."""
    return _library() is not None


def fused_scores(width: int, hidden_sizes: Sequence[int]) -> bool:
    """Whether a bf16 CPU scoring pass over ``[s, a]`` inputs ``width`` wide through ``hidden_sizes`` fits the fused
    kernel: it built and passed its probe here, and every padded layer fits. (Whether a run uses the kernel at all
    is its backend's: ``fast.backend.Backend.fused``.)"""
    lib = _library()
    return lib is not None and max(_pad(width), *map(_pad, hidden_sizes)) <= lib.qt_max_width()


def _pad(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


def _cache_dir() -> Path:
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(root) / "qtopt_torchrl"


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags as ``/proc/cpuinfo`` lists them (empty where there is none to read), less the
    AVX-512 and AMX ones where torch and oneDNN are told not to use them (``isa_capped``)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = frozenset(word for line in f if line.startswith("flags") for word in line.split(":", 1)[1].split())
    except OSError:
        return frozenset()
    if isa_capped():
        flags = frozenset(f for f in flags if not f.startswith(("avx512", "amx")))
    return flags


def isa_capped() -> bool:
    """Whether ``ATEN_CPU_CAPABILITY`` (torch's kernels) or ``ONEDNN_MAX_CPU_ISA`` (oneDNN's) caps this process
    below AVX-512: then it computes as an AVX2 CPU would, and ``precision.cem=auto`` picks what it picks there
    (fp32), so ``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2`` measures an AVX2 machine's path on a newer CPU."""
    aten = os.environ.get("ATEN_CPU_CAPABILITY", "").strip().lower()
    onednn = os.environ.get("ONEDNN_MAX_CPU_ISA", os.environ.get("DNNL_MAX_CPU_ISA", "")).strip().upper()
    return aten in ("default", "avx2") or (bool(onednn) and not onednn.startswith(("AVX512", "AVX10", "AMX", "ALL")))


def _cpu_has_amx() -> bool:
    return {"amx_tile", "amx_bf16", "avx512_bf16", "avx512bw", "avx512vl", "avx512dq"} <= cpu_flags()


def _build(compiler: str) -> Path:
    """The kernel's shared library, compiled once per source, flags and compiler (atomically, so parallel
    processes may race to build it). A new build removes the cache's builds of other sources, flags or
    compilers (30 KB each, one per version of the kernel otherwise); a process still using one keeps its
    mapping, and a checkout of another version rebuilds its own in about a second."""
    source = _SOURCE.read_bytes()
    key = hashlib.sha256(source + " ".join((compiler, *_FLAGS)).encode()).hexdigest()[:16]
    target = _cache_dir() / f"fused_mlp-{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        command = [compiler, *_FLAGS, str(_SOURCE), "-o", tmp, "-lm"]
        done = subprocess.run(command, capture_output=True, text=True, timeout=300)
        if done.returncode != 0:
            raise RuntimeError(done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"exit {done.returncode}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    for stale in target.parent.glob("fused_mlp-*.so"):
        if stale != target:
            stale.unlink(missing_ok=True)
    return target


@functools.cache
def _library() -> ctypes.CDLL | None:
    """The loaded kernel, or ``None`` where it cannot run here (said once where it should have)."""
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not _cpu_has_amx() or compiler is None:
        return None
    try:
        lib = ctypes.CDLL(str(_build(compiler)))
    except (OSError, RuntimeError, subprocess.SubprocessError) as err:
        warnings.warn(
            f"precision.fused: building the fused AMX scorer failed ({err}); the CEM uses oneDNN's calls "
            f"(the kernel needs a C compiler, $CC or cc, and a writable {_cache_dir()}; precision.fused=false "
            "chooses oneDNN's calls without this warning)"
        )
        return None
    pointer, i32, i64, f32 = ctypes.c_void_p, ctypes.c_int, ctypes.c_int64, ctypes.c_float
    lib.qt_score.restype = lib.qt_cem.restype = None
    lib.qt_score.argtypes = [pointer, pointer, i64, i64, i32, i32, i32] + [pointer] * 7
    lib.qt_cem.argtypes = [pointer, pointer, ctypes.c_uint64, i64, i32, i32, i32, f32, f32, pointer, pointer, i32, i32, i32]
    lib.qt_cem.argtypes += [pointer] * 8
    lib.qt_normals.restype = None
    lib.qt_normals.argtypes = [ctypes.c_uint64, i64, i32, pointer]
    lib.qt_pack.restype = None
    lib.qt_pack.argtypes = [pointer, i32, i32, i32, i32, pointer]
    lib.qt_iqn_forward.restype = lib.qt_iqn_backward.restype = None
    lib.qt_iqn_forward.argtypes = [pointer, i64, i32, i32, i32, i32, i32, i32] + [pointer] * 4
    lib.qt_iqn_backward.argtypes = [pointer, i64, i32, i32, i32, i32, i32] + [pointer] * 7
    lib.qt_quantile_huber.restype = None
    lib.qt_quantile_huber.argtypes = [pointer, pointer, pointer, i32, i64, i32, i32, f32, pointer, pointer]
    if lib.qt_request_amx() != 0:  # the kernel refused AMX state (an old kernel, a sandbox)
        return None
    if not _probe(lib):
        warnings.warn("precision.fused: the fused AMX scorer disagrees with fp32 on its probe; the CEM uses oneDNN's calls")
        return None
    return lib


def _probe(lib) -> bool:
    """The kernel against an fp32 pass on a small fixed critic (its own generator: the global RNG, and so
    the runs' samples, stay untouched); padding in every dimension and a partial last block."""
    g = torch.Generator().manual_seed(0)
    obs_dim, act_dim, sizes, batch, samples = 5, 3, (40, 24), 7, 5
    weights = [torch.randn(sizes[0], obs_dim + act_dim, generator=g) / 3, torch.randn(sizes[1], sizes[0], generator=g) / 6]
    biases = [torch.randn(n, generator=g) * 0.1 for n in sizes]
    head, head_bias = torch.randn(sizes[1], generator=g) / 5, torch.tensor([0.25])
    states, actions = torch.randn(batch, obs_dim, generator=g), torch.rand(batch, samples, act_dim, generator=g) * 2 - 1
    x = torch.cat([states.unsqueeze(1).expand(-1, samples, -1), actions], -1)
    for w, b in zip(weights, biases):
        x = torch.relu(F.linear(x, w, b))
    want = x @ head + head_bias
    return all(  # both first layers: the vector one and the tile products over [s, a]
        torch.allclose(_run(lib, states, actions, *_kernel_inputs(lib, weights, biases, head, head_bias, vector)), want,
                       atol=0.05, rtol=0.02)
        for vector in (True, False)
    )


def _packed(lib, weight: torch.Tensor) -> torch.Tensor:
    """``[N, K]`` fp32 -> its B tiles, ``[N_pad * K_pad]`` bf16 (zero-padded), by ``qt_pack``."""
    weight = weight.detach().float().contiguous()
    n, k = weight.shape
    out = torch.empty(_pad(n) * _pad(k), dtype=torch.bfloat16)
    lib.qt_pack(weight.data_ptr(), n, k, _pad(n), _pad(k), out.data_ptr())
    return out


def _padded(v: torch.Tensor) -> torch.Tensor:
    """A vector as fp32 ``[pad(n)]``, zero-padded (itself where it already is)."""
    v = v.detach().reshape(-1).float()
    return (v if v.shape[0] == _pad(v.shape[0]) else F.pad(v, (0, _pad(v.shape[0]) - v.shape[0]))).contiguous()


_VECTOR_FIRST_MAX_ACT = 4  # fused_mlp.c: FIRST_MAX_ACT


def vector_first_layer(act_dim: int, layers: int) -> bool:
    """Whether the kernel computes a critic's first layer in fp32 vector arithmetic, the state half once per
    state (``fused_mlp.c: first_rows``), rather than as bf16 tile products over ``[s, a]``: for actions of up to
    4 dimensions (each adds a multiply-add per unit and row: the targets' CEM 12% faster at 2, even at 4, 7%
    slower at 6) and critics of two layers or more (with one, the first layer is the last, whose outputs the
    head reads)."""
    return 1 <= act_dim <= _VECTOR_FIRST_MAX_ACT and layers >= 2


def _kernel_inputs(lib, weights, biases, head, head_bias, vector: bool):
    """The layers in the kernel's layouts: ``(packed weights, padded biases, first, padded head, head bias,
    widths)``. With ``vector`` (``vector_first_layer``), the kernel computes the first layer in vector
    arithmetic: ``first`` is its weight transposed and padded, ``[obs + act, N_pad]`` fp32, and its packed slot
    is empty; else ``first`` is ``None``."""
    packed = [None if vector and i == 0 else _packed(lib, w) for i, w in enumerate(weights)]
    first = None
    if vector:
        w = weights[0].detach().float()
        first = F.pad(w.t(), (0, _pad(w.shape[0]) - w.shape[0])).contiguous()
    widths = [_pad(weights[0].shape[1])]  # the padded input width, then each layer's padded output width
    for w in weights:
        widths.append(_pad(w.shape[0]))
    return packed, [_padded(b) for b in biases], first, _padded(head), head_bias.detach().reshape(1).float(), widths


def _pointer(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _arrays(packed, biases, first, widths):
    """The layers' widths and pointers as the kernel takes them (ctypes arrays; ``first``'s pointer or NULL)."""
    return (
        (ctypes.c_int * len(widths))(*widths),
        (ctypes.c_void_p * len(packed))(*map(_pointer, packed)),
        (ctypes.c_void_p * len(biases))(*(b.data_ptr() for b in biases)),
        _pointer(first),
    )


def _run(lib, states, actions, packed, biases, first, head, head_bias, widths) -> torch.Tensor:
    """``[B, obs]``, ``[B, S, A]`` fp32 -> ``[B, S]`` scores, by the kernel."""
    states, actions = states.float().contiguous(), actions.float().contiguous()
    batch, samples, act_dim = actions.shape
    scores = torch.empty(batch, samples)
    lib.qt_score(states.data_ptr(), actions.data_ptr(), batch, samples, states.shape[1], act_dim, len(packed),
                 *_arrays(packed, biases, first, widths), head.data_ptr(), head_bias.data_ptr(), scores.data_ptr())
    return scores


def _run_cem(lib, states, noise, low, high, elites, init_std, std_floor, packed, biases, first, head, head_bias,
             widths, shape=None):
    """The kernel's CEM: ``(best action [B, A], its score [B])`` from the draws ``noise [I, B, S, A]``, or with
    ``noise`` ``None`` from its own (``own_normals``) for ``shape = (I, B, S, A)``, seeded from torch's
    generator."""
    states = states.float().contiguous()
    low, high = low.float().contiguous(), high.float().contiguous()
    if noise is None:
        iterations, batch, samples, act_dim = shape
        seed, pointer = _seed(), None
    else:
        noise = noise.float().contiguous()
        (iterations, batch, samples, act_dim), seed, pointer = noise.shape, 0, noise.data_ptr()
    action, score = torch.empty(batch, act_dim), torch.empty(batch)
    lib.qt_cem(states.data_ptr(), pointer, seed, batch, samples, iterations, elites, init_std, std_floor,
               low.data_ptr(), high.data_ptr(), states.shape[1], act_dim, len(packed),
               *_arrays(packed, biases, first, widths),
               head.data_ptr(), head_bias.data_ptr(), action.data_ptr(), score.data_ptr())
    return action, score


def _seed() -> int:
    """A seed for the kernel's draws, from torch's default generator (so ``torch.manual_seed`` fixes them)."""
    return int(torch.randint(0, 2**62, (1,)).item())


def own_normals(seed: int, stream: int, n: int) -> torch.Tensor:
    """The first ``n`` standard normals of stream ``stream`` of ``seed``, as the kernel's CEM draws them
    (stream ``b * iterations + it``: state b's round it), ``[n]``."""
    out = torch.empty(n)
    _library().qt_normals(seed, stream, n, out.data_ptr())
    return out


class FusedScorer:
    """The CEM scorer ``actions [B, S, A] -> Q [B, S]`` (fp32) on the kernel, for states ``observation
    [B, obs]``; ``maximize`` runs the whole CEM in it (``cem.cem_maximize`` hands it over).

    Args:
        observation: the states.
        weights, biases: the ReLU MLP's layers, ``[N, K]`` and ``[N]``, the first over ``[s, a]``.
        head_weight, head_bias: its linear head, ``[H]`` (or ``[1, H]``) and one element.
    Needs ``fused_scores``.
    """

    def __init__(self, observation, weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor],
                 head_weight: torch.Tensor, head_bias: torch.Tensor):
        self.lib = _library()
        self.states = observation.detach().float().contiguous()
        vector = vector_first_layer(weights[0].shape[1] - self.states.shape[1], len(weights))
        with torch.no_grad():
            self.kernel = _kernel_inputs(self.lib, weights, biases, head_weight, head_bias, vector)

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        return _run(self.lib, self.states, actions, *self.kernel)

    def maximize(self, low: torch.Tensor, high: torch.Tensor, num_elites: int, init_std: float, std_floor: float,
                 noise: torch.Tensor | None, iterations: int = 2, samples: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
        """``cem_maximize`` over the box ``[low, high]`` with the standard-normal draws ``noise [I, B, S, A]``, or
        where ``noise`` is ``None`` with the kernel's own for ``iterations`` rounds of ``samples``:
        ``(best action [B, A], its score [B])``."""
        args = (self.states, noise, low, high, num_elites, init_std, std_floor, *self.kernel)
        return _run_cem(self.lib, *args, shape=(iterations, self.states.shape[0], samples, low.shape[-1]))


def _runs_here(*tensors: torch.Tensor) -> bool:
    """Whether a kernel may take ``tensors``: fp32 CPU tensors, outside ``torch.compile``, with the kernel built here.
    (Whether a run uses the kernels at all is its backend's: ``fast.backend.Backend.fused``.)"""
    return (
        not torch.compiler.is_compiling()
        and all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)
        and _library() is not None
    )


def fused_quantile_applies(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor) -> bool:
    """Whether ``quantile_huber_loss(pred, target, taus)`` runs on the kernel: fp32 CPU tensors, gradients
    wanted for ``pred`` only (the loss modules' targets and fractions carry none), shapes ``[B, N]``, ``[B, M]`` and
    ``[B, N]`` or ``[N]``, outside
    ``torch.compile``, with the kernel built here."""
    return (
        pred.dim() == 2 and target.dim() == 2 and pred.shape[0] == target.shape[0]  # (else the formula says why not)
        and taus.shape in (pred.shape, pred.shape[-1:])
        and not target.requires_grad and not taus.requires_grad and _runs_here(pred, target, taus)
    )


class _QuantileHuber(torch.autograd.Function):
    """The quantile Huber loss per sample ``[B]`` from ``qt_quantile_huber``: its forward pass computes the
    gradient too, which backward scales."""

    @staticmethod
    def forward(ctx, pred, target, taus, kappa):
        pred, target, taus = pred.detach().contiguous(), target.contiguous(), taus.contiguous()
        batch, n = pred.shape
        loss, grad = torch.empty(batch), torch.empty(batch, n)
        _library().qt_quantile_huber(pred.data_ptr(), target.data_ptr(), taus.data_ptr(), int(taus.dim() == 2), batch,
                                     n, target.shape[1], kappa, loss.data_ptr(), grad.data_ptr())
        ctx.save_for_backward(grad)
        return loss

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_loss):
        (grad,) = ctx.saved_tensors
        return grad * grad_loss.unsqueeze(-1), None, None, None


def fused_quantile_huber(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor, kappa: float) -> torch.Tensor:
    """``objectives.functional.quantile_huber_loss`` on the kernel (where ``fused_quantile_applies``):
    ``pred [B, N]``, ``target [B, M]``, ``taus [B, N]`` or ``[N]`` -> ``[B]``."""
    return _QuantileHuber.apply(pred, target, taus, float(kappa))


def fused_iqn_applies(features: torch.Tensor, taus: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether ``fused_iqn_head(features, taus, weight, bias)`` runs on the kernel: fp32 CPU tensors, no
    gradient wanted for the fractions (they are sampled, not learned), at most ``MAX_WIDTH`` cosines, outside
    ``torch.compile``, with the kernel built here."""
    return (not taus.requires_grad and _runs_here(features, taus, weight)
            and _pad(weight.shape[1]) <= _library().qt_max_width())


IQN_PARTS = 2  # (fused_mlp.c's IQN_PARTS: the bf16 parts of each operand of the IQN head's tile products)


def _split_parts(x: torch.Tensor) -> list[torch.Tensor]:
    """``IQN_PARTS`` bf16 parts whose sum is fp32 ``x`` to 2^-17 of it (8 significand bits each)."""
    parts = []
    for _ in range(IQN_PARTS):
        parts.append(x.to(torch.bfloat16))
        x = x - parts[-1].float()
    return parts


def _iqn_packed(lib, weight: torch.Tensor, np_: int, hp: int) -> torch.Tensor:
    """The embedding's weight ``[H, n]`` as the kernel's B tiles over K' = 2 n: its two bf16 parts side by side
    (``fused_mlp.c: qt_iqn_forward``), zero-padded to ``[hp, np]`` each (each part is exact in bf16, so the
    packing's rounding keeps it)."""
    w = F.pad(weight.detach().float(), (0, np_ - weight.shape[1], 0, hp - weight.shape[0]))
    return _packed(lib, torch.cat([p.float() for p in _split_parts(w)], 1))


def _iqn_forward(taus: torch.Tensor, heads):
    """The kernel's forward of ``heads`` ``[(features [B, H], weight [H, n], bias [H])]`` at the same fractions
    ``taus [B, T]`` (the cosines computed once for all): ``([z [B, T] per head], what a backward of head 0 reads:
    (taus, its features, packed weight and bias, the padded sizes))``."""
    lib = _library()
    batch, t_rows = taus.shape
    h, n = heads[0][1].shape
    np_, hp, t_pad = _pad(n), _pad(h), _pad(t_rows)
    taus = taus.detach().float().contiguous()
    # (held in lists until the call returns: the kernel reads them)
    packed = [_iqn_packed(lib, weight, np_, hp) for _, weight, _ in heads]
    biases = [_padded(bias) for _, _, bias in heads]
    features = [F.pad(u.detach().float(), (0, hp - h)).contiguous() for u, _, _ in heads]
    zs = [torch.empty(batch, t_rows) for _ in heads]
    array = lambda ts, kind=ctypes.c_void_p: (kind * len(ts))(*(t.data_ptr() for t in ts))  # noqa: E731
    lib.qt_iqn_forward(taus.data_ptr(), batch, t_rows, t_pad, n, np_, hp, len(heads), array(packed), array(biases),
                       array(features), array(zs))
    return zs, (taus, features[0], packed[0], biases[0], (batch, t_rows, t_pad, n, np_, h, hp))


class _IQNHead(torch.autograd.Function):
    """``z [B, T] = sum_j u[b, j] relu(cos(pi i taus[b, t]) . weight[j] + bias[j])`` on the kernel (see
    ``fused_iqn_head``). The forward keeps nothing of the ``[B, T, H]`` embedding: the backward recomputes each
    32-row block's ``relu(pre)`` in cache (writing and re-reading 8 MB cost more than the recomputation), and the
    cosines, transposed as its products want them."""

    @staticmethod
    def forward(ctx, u, taus, weight, bias):
        (z,), kept = _iqn_forward(taus, [(u, weight, bias)])
        if any(ctx.needs_input_grad):
            ctx.kernel = kept
        return z

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_z):
        taus, u_p, packed, bias, (batch, t_rows, t_pad, n, np_, h, hp) = ctx.kernel
        g = F.pad(grad_z.float(), (0, t_pad - t_rows)).contiguous()
        grad_u, grad_wt, grad_bias = torch.empty(batch, hp), torch.empty(np_, hp), torch.empty(hp)
        _library().qt_iqn_backward(taus.data_ptr(), batch, t_rows, t_pad, n, np_, hp, u_p.data_ptr(), packed.data_ptr(),
                                   bias.data_ptr(), g.data_ptr(), grad_u.data_ptr(), grad_wt.data_ptr(),
                                   grad_bias.data_ptr())
        return grad_u[:, :h], None, grad_wt[:n, :h].t(), grad_bias[:h]


def fused_iqn_head(features: torch.Tensor, taus: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """IQN's quantiles at the last hidden layer without the head's bias, on the kernel (where
    ``fused_iqn_applies``): ``features [B, H]`` (the hidden features times the head's weight), fractions ``taus
    [B, T]``, the cosine embedding's ``weight [H, n]`` and ``bias [H]`` -> ``sum_j features[b, j]
    relu(cos(pi i taus[b, t]) . weight[j] + bias[j])``, ``[B, T]``, differentiable in features, weight and bias.
    The cosines are computed in the kernel (the argument rounded as torch's ``cos(pi * tau * i)`` rounds it);
    Within about 3e-5 of the fp32 formula's scale: the tile products run on two-part bf16 splits, three products
    per fp32 product (``fused_mlp.c``)."""
    return _IQNHead.apply(features, taus, weight, bias)


@torch.no_grad()
def fused_iqn_heads(taus: torch.Tensor, heads) -> list[torch.Tensor]:
    """``fused_iqn_head`` of several heads ``[(features, weight, bias)]`` at the same fractions ``taus [B, T]``
    (no gradient), the cosines computed once for all: the Bellman target's theta1 and theta2."""
    return _iqn_forward(taus, heads)[0]
