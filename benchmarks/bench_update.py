"""Gradient updates per second at paper settings: this project's update against baselines, one run.

An *update* is what the trainer does per gradient step with gpb = 1: one Bellman update (sample 256
transitions from the data buffer, CEM 64/6/2 over theta1 for a*, re-score with theta1 and theta2)
plus one gradient step on the 256x256 critic over that batch and one target update. (The paper's
training buffer holds exactly one batch, so the trainer trains on the batch itself:
``BellmanUpdater.holds_one_batch``; ``profile_update.py --through-buffer`` times the round trip.)

Compared in the same process, on the same data:
- ``project``: the library's update with ``precision.cem=auto`` (bf16 scoring where supported: on an
  AMX CPU, the fused AMX kernel), as the trainer runs it: on plain tensors (``fast.update.PlainUpdate``)
  where that applies, as at these settings; ``general``: the same update through the replay buffer, the
  loss module and autograd (what every other configuration runs);
- ``onednn``: the general update with ``precision.fused=false``, the scorer of three oneDNN calls per pass (the
  default until session 5; where the kernel cannot run, on AVX512-BF16 CPUs without AMX, the default);
- ``generic``: the general update with the generic bf16 scorer (broadcast state half, fp32 head), and
  ``generic+compile`` with its element-wise stages compiled (``precision.compile``);
- ``fp32``: the same code with ``precision.cem=fp32``;
- ``per_state``: a naive QT-Opt update whose target CEM loops over the states of the batch,
  each scored by a full concat(s, a) MLP pass (the shape of public per-state implementations).

Then the default configuration's update (``conf/config.yaml`` as ``make run`` trains it, built by the real
``Trainer`` on Reacher), its FLOPs counted (``bench_frame.FlopCount``), against the machine's matmul peak measured
in the same run: fp32, and bf16 where the CPU has bf16 arithmetic (a 1024^3 matmul on the same threads).

Usage: python benchmarks/bench_update.py [--seconds S] [--threads T] [--envs reacher,halfcheetah]
       [--agents q2r_opt,q2f_opt,q2f_opt_first]   (the distributional agents' cost relative to qtopt's update
       and to its general update)
The last line is ``updates_per_s=<x> ratio_vs_fp32=<y> ratio_vs_per_state=<z> peak_fraction=<f>`` for Reacher
sizes: ``f`` is the default update's FLOP rate over the measured peak of the precision its search scores in.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from qtopt_torchrl.allocator import keep_freed_memory  # noqa: E402
from qtopt_torchrl.bellman import BellmanUpdater  # noqa: E402
from qtopt_torchrl.data import make_data_buffer, make_training_buffer  # noqa: E402
from qtopt_torchrl.modules import CEMConfig, IQNCritic, MLPCritic, QRCritic  # noqa: E402
from qtopt_torchrl.fast import Backend  # noqa: E402
from qtopt_torchrl.objectives import PolyakLagUpdate, QTOptLoss, QuantileQTOptLoss, make_optimizer  # noqa: E402
from qtopt_torchrl.update import make_update  # noqa: E402
from tensordict import TensorDict  # noqa: E402

SIZES = {"reacher": (9, 2), "halfcheetah": (26, 6)}  # (observation_dim, action_dim)
BATCH, HIDDEN, CEM = 256, [256, 256], CEMConfig(64, 6, 2)


def random_transitions(n: int, obs_dim: int, act_dim: int) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(n, obs_dim),
            "action": torch.rand(n, act_dim) * 2 - 1,
            "next": {
                "observation": torch.randn(n, obs_dim),
                "reward": torch.randn(n, 1),
                "terminated": torch.rand(n, 1) < 0.01,
                "truncated": torch.zeros(n, 1, dtype=torch.bool),
                "done": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def make_critic(agent: str, obs_dim: int, act_dim: int):
    """Paper-sized critics: QT-Opt's scalar MLP, Q2R-Opt's 100 quantiles, Q2F-Opt's IQN with K = 32 scoring
    fractions and the embedding at the last hidden layer (``q2f_opt``, the default) or the first
    (``q2f_opt_first``, K = 8: the CEM runs the second layer once per fraction)."""
    if agent == "qtopt":
        return MLPCritic(obs_dim, act_dim, HIDDEN)
    if agent == "q2r_opt":
        return QRCritic(obs_dim, act_dim, HIDDEN, num_quantiles=100)
    if agent == "q2f_opt":
        return IQNCritic(obs_dim, act_dim, HIDDEN, num_scoring_taus=32)
    if agent == "q2f_opt_first":
        return IQNCritic(obs_dim, act_dim, HIDDEN, num_scoring_taus=8, embedding_layer="first")
    raise ValueError(f"unknown agent {agent!r}")


def update_parts(obs_dim: int, act_dim: int, backend: Backend, agent: str = "qtopt"):
    """The library's components of one update on ``backend`` (``scorer_path``'s): ``(loss, target updater, optimizer,
    training buffer, Bellman updater)`` over a data buffer of 50k random transitions."""
    critic = make_critic(agent, obs_dim, act_dim)
    low, high = -torch.ones(act_dim), torch.ones(act_dim)
    if agent == "qtopt":
        loss = QTOptLoss(critic, low, high, cem=CEM, backend=backend)
    else:
        loss = QuantileQTOptLoss(critic, low, high, cem=CEM, backend=backend)
    updater = PolyakLagUpdate(loss, tau=0.005, lag=100)
    optimizer = make_optimizer(loss.parameters(), 3e-4, torch.device("cpu"), max_grad_norm=10.0)  # the trainer's default
    data = make_data_buffer(50_000, BATCH)
    data.extend(random_transitions(50_000, obs_dim, act_dim))
    training = make_training_buffer(BATCH, BATCH)
    return loss, updater, optimizer, training, BellmanUpdater(loss, data, training, BATCH)


def project_update(obs_dim: int, act_dim: int, path: str = "fused", agent: str = "qtopt", plain: bool = True):
    """The library's own update step on the backend of ``path`` (``scorer_path``), built from its components as the
    trainer builds it (``update.make_update``): ``PlainUpdate`` (``fast/update.py``) where it applies and ``plain``,
    else the general update (the paper's one-batch training buffer skipped: ``BellmanUpdater.holds_one_batch``)."""
    loss, updater, optimizer, training, bellman = update_parts(obs_dim, act_dim, scorer_path(path), agent)
    return make_update(loss, optimizer, updater, bellman, 1, fast=plain)


class ConcatCritic(torch.nn.Module):
    """Q(s, a) = MLP(concat(s, a)), as most public implementations write it."""

    def __init__(self, obs_dim, act_dim):
        super().__init__()
        layers, n_in = [], obs_dim + act_dim
        for h in HIDDEN:
            layers += [torch.nn.Linear(n_in, h), torch.nn.ReLU()]
            n_in = h
        self.net = torch.nn.Sequential(*layers, torch.nn.Linear(n_in, 1))

    def forward(self, obs, act):
        return self.net(torch.cat([obs, act], -1))


def per_state_update(obs_dim: int, act_dim: int):
    """Baseline: a QT-Opt update whose target CEM runs one state at a time, in fp32."""
    import copy

    critic = ConcatCritic(obs_dim, act_dim)
    target1, target2 = copy.deepcopy(critic), copy.deepcopy(critic)
    optimizer = torch.optim.Adam(critic.parameters(), lr=3e-4)
    data = random_transitions(50_000, obs_dim, act_dim)

    def cem_one_state(net, s):
        mean, std = torch.zeros(act_dim), torch.ones(act_dim)
        best_a, best_q = None, -float("inf")
        for _ in range(CEM.num_iterations):
            a = (mean + std * torch.randn(CEM.num_samples, act_dim)).clamp(-1, 1)
            q = net(s.expand(CEM.num_samples, -1), a).squeeze(-1)
            top_q, idx = q.topk(CEM.num_elites)
            if top_q[0] > best_q:
                best_q, best_a = top_q[0].item(), a[idx[0]]
            mean, std = a[idx].mean(0), a[idx].std(0, unbiased=False).clamp_min(CEM.std_floor)
        return best_a

    def step():
        batch = data[torch.randint(0, 50_000, (BATCH,))]
        with torch.no_grad():
            next_obs = batch["next", "observation"]
            a_star = torch.stack([cem_one_state(target1, s) for s in next_obs])
            v = torch.minimum(target1(next_obs, a_star), target2(next_obs, a_star)).squeeze(-1)
            y = batch["next", "reward"].squeeze(-1) + 0.99 * (1 - batch["next", "terminated"].float().squeeze(-1)) * v
        q = critic(batch["observation"], batch["action"]).squeeze(-1)
        loss = torch.nn.functional.huber_loss(q, y)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            for p, p1 in zip(critic.parameters(), target1.parameters()):
                p1.lerp_(p, 0.005)

    return step


def scorer_path(path: str, precision: str = "auto") -> Backend:
    """The backend of the bf16 CEM scorer a variant's update uses: ``fused`` (the default on AMX CPUs: the fused AMX
    kernel, ``fast/kernel.py``), ``onednn`` (three oneDNN calls per scoring pass, ``precision.fused=false``: the
    default on AMX / AVX512-BF16 CPUs until session 5, and where the kernel cannot run), ``generic`` (the state half
    broadcast into the first layer, an fp32 head: what every other device runs, and the CPU default until session
    3); ``+compile`` adds ``precision.compile``; ``fp32``: ``precision.cem=fp32``. (Each is what ``Backend.choose``
    picks for those settings here, and ``generic`` the same with the scoring path set to it.)"""
    name, compiled = path.removesuffix("+compile"), path.endswith("+compile")
    if name == "fp32":
        return Backend.choose("fp32", "cpu", compile=compiled)
    backend = Backend.choose(precision, "cpu", fused=name == "fused", compile=compiled)
    return dataclasses.replace(backend, scoring="generic") if name == "generic" else backend


def compare(variants: dict, seconds: float, rounds: int = 5) -> dict[str, float]:
    """Updates/s of each variant, timed round-robin in ``rounds`` windows of ``seconds / rounds`` each;
    a variant's rate is its best window. The machine is shared: interleaving gives every variant the
    same background load, and the best window is the least disturbed one.

    ``variants`` maps a name to ``(step, compiled)``: ``compiled``, whether its first calls compile (more warm-up).
    """
    best = dict.fromkeys(variants, 0.0)
    for name, (step, compiled) in variants.items():  # warm-up (and compilation)
        for _ in range(10 if compiled else 3):
            step()
    for _ in range(rounds):
        for name, (step, _) in variants.items():
            n, start = 0, time.perf_counter()
            while time.perf_counter() - start < seconds / rounds or n == 0:
                step()
                n += 1
            best[name] = max(best[name], n / (time.perf_counter() - start))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="timed seconds per variant (over --rounds windows)")
    parser.add_argument(
        "--rounds", type=int, default=10,
        help="interleaved windows per variant, each keeping its best: more give each variant more chances of an "
             "undisturbed window on a shared machine (default 10)",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--envs", default="halfcheetah,reacher", help="comma-separated: reacher, halfcheetah")
    parser.add_argument(
        "--system-malloc", action="store_true", help="leave glibc's allocator thresholds alone (qtopt_torchrl.allocator)"
    )
    parser.add_argument("--recipe", default="", help="also time and count this recipe's update against the peak (lean)")
    parser.add_argument("--agents", default="", help="also time these agents (q2r_opt, q2f_opt, q2f_opt_first) against qtopt, Reacher sizes")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    kept = False if args.system_malloc else keep_freed_memory()
    torch.manual_seed(0)
    dtype = Backend.choose("auto", "cpu").dtype
    print(
        f"# machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}; "
        f"auto precision -> {dtype or 'fp32'}; freed memory kept for reuse: {kept}"
    )
    print(f"# batch {BATCH}, CEM {CEM.num_samples}/{CEM.num_elites}/{CEM.num_iterations}, critic {HIDDEN}")
    last = None
    for env in args.envs.split(","):
        obs_dim, act_dim = SIZES[env]
        bf16 = dtype == torch.bfloat16  # (without bf16 arithmetic the oneDNN and bf16 scorers do not run)
        variants = {
            "project": (project_update(obs_dim, act_dim, "fused"), False),
            "general": (project_update(obs_dim, act_dim, "fused", plain=False), False),
            "fp32": (project_update(obs_dim, act_dim, "fp32"), False),
            "per_state": (per_state_update(obs_dim, act_dim), False),
        }
        if bf16:
            variants.update({
                "onednn": (project_update(obs_dim, act_dim, "onednn", plain=False), False),
                "generic": (project_update(obs_dim, act_dim, "generic", plain=False), False),
                "generic+compile": (project_update(obs_dim, act_dim, "generic+compile", plain=False), True),
            })
        r = compare(variants, args.seconds, args.rounds)
        scorers = (f"oneDNN scorer {r['onednn']:.1f}; generic bf16 scorer {r['generic']:.1f}, with precision.compile "
                   f"{r['generic+compile']:.1f}; " if bf16 else "(no bf16 arithmetic here: the project's update is fp32) ")
        print(
            f"{env} (obs {obs_dim}, act {act_dim}): project {r['project']:.1f} updates/s, its general update "
            f"{r['general']:.1f}; {scorers}fp32 {r['fp32']:.1f}; per-state loop {r['per_state']:.2f}"
        )
        if env == "reacher" or last is None:
            last = (r["project"], r["fp32"], r["per_state"])
    if args.agents:
        # qtopt as the trainer runs it (PlainUpdate) and its general update: the distributional agents run the
        # general path, and so do every PER, noisy-net or mixed-data configuration of any agent
        agents = ["qtopt", *args.agents.split(",")]
        variants = {agent: (project_update(9, 2, "fused", agent), False) for agent in agents}
        variants["qtopt_general"] = (project_update(9, 2, "fused", plain=False), False)
        r = compare(variants, args.seconds, args.rounds)
        for agent in agents[1:]:
            print(f"{agent}: {r[agent]:.1f} updates/s, {r['qtopt'] / r[agent]:.2f}x the cost of qtopt ({r['qtopt']:.1f} "
                  f"updates/s), {r['qtopt_general'] / r[agent]:.2f}x its general update ({r['qtopt_general']:.1f})")
    project, fp32, per_state = last
    fraction = default_update_against_peak(args.seconds, args.rounds)
    if args.recipe:
        default_update_against_peak(args.seconds, args.rounds, args.recipe)
    print(f"updates_per_s={project:.1f} ratio_vs_fp32={project / fp32:.2f} ratio_vs_per_state={project / per_state:.1f} "
          f"peak_fraction={fraction:.3f}")


def matmul_peak(dtype: torch.dtype, n: int = 1024, seconds: float = 1.0) -> float:
    """FLOP/s of an ``n x n`` by ``n x n`` matmul in ``dtype`` on the current threads (best of a few windows)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(3):
        a @ b
    best = 0.0
    for _ in range(5):
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds / 5 or count == 0:
            a @ b
            count += 1
        best = max(best, 2 * n**3 * count / (time.perf_counter() - start))
    return best


def default_update_against_peak(seconds: float, rounds: int, recipe: str | None = None) -> float:
    """Time and count the default configuration's update (or ``recipe``'s); print it beside the measured matmul
    peaks; return the fraction of the peak of the precision its search scores in."""
    import tempfile

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_frame import FlopCount, compose_run  # noqa: E402

    from qtopt_torchrl.trainer import Trainer  # noqa: E402

    common = [f"threads={torch.get_num_threads()}", "total_frames=100000"]
    cfg = compose_run(recipe, "reacher", common)

    def built(config, run_dir):
        trainer = Trainer(config, run_dir)
        rollouts = trainer._rollouts()
        while len(trainer.data) < 4096:  # random frames: the warm-up's data
            trainer._ingest(next(rollouts), 0)
        rollouts.close()
        return trainer

    with tempfile.TemporaryDirectory() as run_dir:
        rate = compare({"default": (built(cfg, run_dir).update, False)}, seconds, rounds)["default"]
    # (counted in fp32: oneDNN's bf16 calls and the fused kernel are opaque to the counter; the FLOPs are the same)
    with tempfile.TemporaryDirectory() as run_dir:
        counting = built(compose_run(recipe, "reacher", [*common, "precision.cem=fp32"]), run_dir)
        for _ in range(3):
            counting.update()
        with FlopCount() as flops:
            counting.update()
    scoring = Backend.from_config(cfg.precision, "cpu").dtype or torch.float32
    peaks = {"fp32": matmul_peak(torch.float32)}
    if scoring == torch.bfloat16:
        peaks["bf16"] = matmul_peak(torch.bfloat16)
    name = "bf16" if scoring == torch.bfloat16 else "fp32"
    achieved = flops.total * rate
    print(f"{recipe or 'default'} update (search {cfg.search.kind}, Reacher): "
          f"{rate:.1f} updates/s x {flops.total / 1e9:.3f} GFLOP = {achieved / 1e9:.1f} GFLOP/s; matmul peak "
          + ", ".join(f"{k} {v / 1e9:.1f} GFLOP/s" for k, v in peaks.items())
          + f"; {achieved / peaks[name]:.1%} of the {name} peak (its search scores in {name})")
    return achieved / peaks[name]


if __name__ == "__main__":
    main()
