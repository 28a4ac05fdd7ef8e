"""Would a learned proposal sharpen the CEM's argmax? A screen on a trained checkpoint (issue 20, docs/learning.md 7f).

    python benchmarks/proposal_screen.py RUN_DIR [--steps 20000] [--episodes 100] [--stds 0.1,0.05,0.02] [--json OUT]

Trains a deterministic proposal ``pi(s)`` (an MLP, tanh into the action box) by the deterministic policy gradient
(DDPG / TD3's actor loss, ``-Q_theta(s, pi(s))``) on the run's critic, frozen, over the states of the checkpoint's
data buffer; then plays the final evaluation's episodes (the run's seed + 20000, as ``final_eval.json``) with:

- the run's own CEM (from the box centre): it reproduces ``final_eval.json``;
- ``pi`` alone (an actor: what QT-Opt does not do, for scale);
- the CEM started at ``pi(s)`` with each of ``--stds`` (``cem_maximize(..., init_mean=...)``): the argmax is
  still the CEM over the critic, the proposal only says where it starts (the issue's "learned proposal").

Nothing is retrained: if the argmax of this critic near ``pi(s)`` plays better than from the centre, a proposal
trained beside the critic is worth building into the agent; if not, it is not. One JSON line per policy.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from qtopt_torchrl.checkpoint import find_checkpoint, load_checkpoint  # noqa: E402
from qtopt_torchrl.evaluate import load_agent  # noqa: E402
from qtopt_torchrl.evaluation import evaluate_episodes, summarize  # noqa: E402
from qtopt_torchrl.fast.plain import plain_forward, plain_layers  # noqa: E402
from qtopt_torchrl.modules.cem import CEMConfig, cem_maximize, critic_scorer  # noqa: E402
from qtopt_torchrl.modules.critic import network_of  # noqa: E402
from qtopt_torchrl.trainer import final_eval_seed, solved_threshold  # noqa: E402


def make_proposal(observation_dim: int, action_dim: int, hidden: int = 256) -> nn.Module:
    """``pi(s)`` in box units (``u`` in [-1, 1]), TD3's actor shape."""
    return nn.Sequential(nn.Linear(observation_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, action_dim), nn.Tanh())


def train_proposal(theta, states: torch.Tensor, low, high, steps: int, batch: int, lr: float, seed: int) -> tuple[nn.Module, list]:
    """The proposal maximising ``Q_theta(s, pi(s))`` over ``states`` (the critic's tensors ``theta`` frozen)."""
    torch.manual_seed(seed)
    centre, half = (high + low) / 2, (high - low) / 2
    pi = make_proposal(states.shape[-1], low.shape[-1])
    optimizer = torch.optim.Adam(pi.parameters(), lr=lr)
    frozen = [t.detach() for t in theta]
    trace = []
    for step in range(steps):
        s = states[torch.randint(len(states), (batch,))]
        q = plain_forward(frozen, s, centre + half * pi(s))[0]
        loss = -q.mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step % max(1, steps // 10) == 0 or step == steps - 1:
            trace.append((step, -loss.item()))
    return pi, trace


class ProposalCEM(TensorDictModuleBase):
    """The CEM over ``actor``'s critic started at ``pi(s)`` with std ``init_std`` (``None``: ``pi(s)`` itself)."""

    def __init__(self, actor, pi: nn.Module, init_std: float | None, iterations: int):
        super().__init__()
        self.actor, self.pi, self.init_std, self.iterations = actor, pi, init_std, iterations
        self.in_keys, self.out_keys = ["observation"], ["action"]

    @torch.no_grad()
    def forward(self, tensordict):
        observation = tensordict.get("observation")
        flat = observation.reshape(-1, observation.shape[-1])
        low, high = self.actor.low, self.actor.high
        u = self.pi(flat)
        if self.init_std is None:
            action = (high + low) / 2 + (high - low) / 2 * u
        else:
            base = self.actor.config
            config = CEMConfig(base.num_samples, base.num_elites, self.iterations, self.init_std, base.std_floor)
            scorer = critic_scorer(self.actor.critic, flat, self.actor.backend)
            action, _ = cem_maximize(scorer, low, high, flat.shape[0], config, init_mean=u)
        tensordict.set("action", action.reshape(*observation.shape[:-1], -1))
        return tensordict


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run directory with a checkpoint (and its data buffer)")
    parser.add_argument("--steps", type=int, default=20000, help="proposal gradient steps (default 20000)")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--lr", type=float, default=3e-4, help="the proposal's Adam rate (TD3's, default 3e-4)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--stds", default="0.1,0.05,0.02", help="initial stds of the CEM started at pi(s), box units")
    parser.add_argument("--iterations", type=int, default=None, help="CEM rounds from pi(s) (default: the run's)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    cfg, trainer = load_agent(args.run)
    load_checkpoint(find_checkpoint(args.run), {"data_buffer": trainer.data.online})
    buffer = trainer.data.online
    states = buffer.storage[: len(buffer)]["observation"].float()
    theta = plain_layers(network_of(trainer.loss.value_network), trainer.loss.value_network_params)
    actor = trainer.actor
    start = time.perf_counter()
    pi, trace = train_proposal(theta, states, actor.low, actor.high, args.steps, args.batch, args.lr, cfg.seed)
    pi.eval()
    print(json.dumps({"proposal": {"states": len(states), "steps": args.steps, "q_trace": trace,
                                   "seconds": round(time.perf_counter() - start, 1)}}), flush=True)

    seed = final_eval_seed(cfg.seed)
    iterations = args.iterations or actor.config.num_iterations
    policies = [("run's CEM", actor), ("pi alone", ProposalCEM(actor, pi, None, iterations))]
    policies += [(f"CEM from pi, std {std}", ProposalCEM(actor, pi, float(std), iterations)) for std in args.stds.split(",")]
    results = []
    for name, policy in policies:
        start = time.perf_counter()
        returns, lengths = evaluate_episodes(trainer.eval_env, policy, trainer.episode_cap, args.episodes, seed)
        stats = summarize(returns, lengths, solved_threshold(cfg.env.id), frames=trainer.frames, updates=trainer.updates,
                          seed=seed, exploration=False).to_dict()
        row = {"policy": name, "mean": round(stats["mean"], 3), "stderr": round(stats["stderr"], 3),
               "solved_share": stats["solved_share"], "seconds": round(time.perf_counter() - start, 1)}
        results.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"run": str(args.run), "proposal_steps": args.steps, "q_trace": trace,
                                         "iterations": iterations, "results": results}, indent=2) + "\n")
    trainer.eval_env.close()


if __name__ == "__main__":
    main()
