"""How fast this project's QT-Opt update could be without its Python layers: the same update on plain tensors.

``bench_update.py``'s ``project`` update goes through TorchRL's replay buffer and ``LossModule``, TensorDicts,
the critic's modules and autograd. ``plain`` below does the same arithmetic with none of them, at Reacher sizes:
- sample 256 transitions from a 50k-transition store (flat tensors, ``index_select``);
- the targets: the fused kernel's CEM 64/6/2 over theta1 (its own draws), the fp32 re-score of a* by theta1
  and theta2 (``addmm`` chains), clipped double Q;
- the gradient step: forward, the Huber loss's gradient and backward written out (no autograd), the norm
  clip and Adam in one call of torch's fused kernel (as ``ClippedAdam``), the Polyak step.
It is the floor of ``fast/update.py: PlainUpdate`` (the library's version, which the trainer runs): the
same arithmetic without the buffer's own sampler, the loss module's element loss and the reported means.

Both run in one process, interleaved in windows (``bench_update.compare``), each keeping its best window.
Usage: python benchmarks/plain_update.py [--seconds S]
The last line is ``plain_ms=<x> project_ms=<y> ratio=<z>``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_update import BATCH, CEM, HIDDEN, compare, project_update  # noqa: E402

from qtopt_torchrl.allocator import keep_freed_memory  # noqa: E402
from qtopt_torchrl.modules import MLPCritic  # noqa: E402
from qtopt_torchrl.fast.plain import plain_forward  # noqa: E402
from qtopt_torchrl.fast.scorers import fused_scorer  # noqa: E402
from qtopt_torchrl.fast.kernel import fused_scores  # noqa: E402


def plain_update(obs_dim: int = 9, act_dim: int = 2, store: int = 50_000, gamma: float = 0.99, tau: float = 0.005,
                 lr: float = 3e-4, max_grad_norm: float = 10.0):
    critic = MLPCritic(obs_dim, act_dim, HIDDEN)
    theta = [t.detach().clone() for t in (critic.state_layer.weight, critic.state_layer.bias, critic.action_layer.weight,
                                           critic.torso[1].weight, critic.torso[1].bias, critic.head.weight, critic.head.bias)]
    theta1, theta2 = [t.clone() for t in theta], [t.clone() for t in theta]
    exp_avg, exp_avg_sq = [torch.zeros_like(t) for t in theta], [torch.zeros_like(t) for t in theta]
    steps = [torch.zeros(()) for _ in theta]
    obs, act, next_obs = torch.randn(store, obs_dim), torch.rand(store, act_dim) * 2 - 1, torch.randn(store, obs_dim)
    reward, terminated = torch.randn(store), (torch.rand(store) < 0.01).float()
    low, high = -torch.ones(act_dim), torch.ones(act_dim)

    def step():
        idx = torch.randint(0, store, (BATCH,))
        o, a, o2 = obs.index_select(0, idx), act.index_select(0, idx), next_obs.index_select(0, idx)
        scorer = fused_scorer(theta1[:-2], o2, *theta1[-2:])
        a_star, _ = scorer.maximize(low, high, CEM.num_elites, CEM.init_std, CEM.std_floor, None,
                                    CEM.num_iterations, CEM.num_samples)
        v = torch.minimum(plain_forward(theta1, o2, a_star)[0], plain_forward(theta2, o2, a_star)[0]).squeeze(-1)
        y = reward.index_select(0, idx) + gamma * (1 - terminated.index_select(0, idx)) * v
        q, (h0, h1) = plain_forward(theta, o, a)
        q = q.squeeze(-1)
        dq = (q - y).clamp_(-1.0, 1.0).div_(BATCH).unsqueeze_(-1)  # d mean Huber(q - y) / dq, kappa 1
        _, _, _, w1, _, wh, _ = theta
        dh1 = torch.ops.aten.threshold_backward(dq @ wh, h1, 0)
        dh0 = torch.ops.aten.threshold_backward(dh1 @ w1, h0, 0)
        grads = [dh0.t() @ o, dh0.sum(0), dh0.t() @ a, dh1.t() @ h0, dh1.sum(0), dq.t() @ h1, dq.sum(0)]
        norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(theta, grads, exp_avg, exp_avg_sq, [], steps, amsgrad=False, lr=lr, beta1=0.9, beta2=0.999,
                           weight_decay=0.0, eps=1e-8, maximize=False,
                           grad_scale=norm.add_(1e-6).div_(max_grad_norm).clamp_(min=1.0), found_inf=None)
        torch._foreach_lerp_(theta1, theta, tau)

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="timed seconds per variant (in 5 interleaved windows)")
    args = parser.parse_args()
    if not fused_scores(11, HIDDEN):
        sys.exit("the plain update needs the fused AMX kernel (an AMX-BF16 CPU and a C compiler)")
    keep_freed_memory()
    torch.manual_seed(0)
    rates = compare({"plain": (plain_update(), False), "project": (project_update(9, 2, "fused"), False)}, args.seconds)
    plain, project = 1e3 / rates["plain"], 1e3 / rates["project"]
    print(f"reacher sizes: plain tensors {rates['plain']:.1f} updates/s ({plain:.2f} ms), "
          f"this project's update {rates['project']:.1f} updates/s ({project:.2f} ms)")
    print(f"plain_ms={plain:.2f} project_ms={project:.2f} ratio={project / plain:.2f}")


if __name__ == "__main__":
    main()
