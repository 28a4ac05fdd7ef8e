"""One QT-Opt update on plain tensors, for the configurations that need nothing else (the default's).

The general update goes through TorchRL's replay buffer and ``LossModule``, TensorDicts, the critic's modules
and autograd. At paper sizes that machinery cost about 1.3 ms of a 4.9 ms update: the replay sample, the
parameter swaps, the loss's bookkeeping, autograd's nodes (``benchmarks/plain_update.py`` measured the same
arithmetic without it at 3.65 ms). ``PlainUpdate`` does the trainer's update, a Bellman update and one
gradient step, with the same arithmetic and the same random draws, without it:

- the batch: the data buffer's own sampler draws the indices (so the generator advances as it would), and
  the storage's tensors are gathered with ``index_select`` (``data.buffers.UniformReplay.sample_columns``);
- the targets: the fused kernel's CEM over theta1's tensors (``fused_scorer``, its own draws), or, with a
  memory or proposal search (``search.kind=memory`` / ``proposal``: the lean recipes), the search over the
  backend's scorer of theta1 with the batch's slots (``QTOptLoss.target_action``'s call); the fp32
  re-score of a* by theta1 and theta2 (``plain_forward``), clipped double Q (``functional.clipped_double_q_target``,
  as ``QTOptLoss.compute_target``);
- the gradient step: ``plain_forward`` over theta, the Huber (or MSE) loss's gradient and backward written
  out, and ``ClippedAdam.step_with`` (the norm clip and Adam in torch's fused kernel); then the Polyak / lag
  step.

It applies (``PlainUpdate.applies``) to a scalar ReLU ``MLPCritic`` with a plain linear head (no noisy nets), or DDPG's
critic over such a head (``LateActionCritic``, ``recipe=lean_late``: its state trunk's backward written out too),
``QTOptLoss`` with or without target smoothing and the twin critic (one-step data: the n-step returns'
per-transition discounts take the general path), the Huber or MSE loss, a loss backend that scores on the fused kernel
(``Backend.plain_update``: bf16 on an AMX CPU, ``precision.fused``) or a memory / proposal search on any fast backend
(there the general update's machinery was 0.6 of a 7.5 ms lean_proposal update on the AVX2 path), online data in a uniform buffer over a
``LazyTensorStorage`` (``UniformReplay``), the paper's one-batch training buffer, one gradient step per Bellman
update and ``ClippedAdam``. Anything else takes the general path (``qtopt_torchrl.update.GeneralUpdate``; both
are picked by ``make_update`` and called alike). ``tests/test_plain_update.py`` checks that both give the same
parameters after the same updates, ``tests/test_update.py`` that every setting either leaves them equal or
takes the general path.
"""
from __future__ import annotations

import torch
from torchrl.data import LazyTensorStorage, RandomSampler

from qtopt_torchrl.bellman import BellmanUpdater
from qtopt_torchrl.data.buffers import UniformReplay, is_prioritized
from qtopt_torchrl.fast.plain import plain_forward, plain_layers, plain_trunk
from qtopt_torchrl.fast.scorers import fused_scorer, kernel_fits
from qtopt_torchrl.modules.cem import critic_scorer
from qtopt_torchrl.modules.critic import network_of
from qtopt_torchrl.modules.search import MemorySearch, ProposalSearch
from qtopt_torchrl.objectives.functional import clipped_double_q_target
from qtopt_torchrl.objectives.optim import ClippedAdam
from qtopt_torchrl.objectives.qtopt import PolyakLagUpdate, QTOptLoss


class PlainUpdate:
    """The trainer's update (one Bellman update, one gradient step, one target step) on plain tensors.

    Args:
        loss: the ``QTOptLoss`` whose theta, theta1 and theta2 (and twin) it updates.
        optimizer: the ``ClippedAdam`` over the loss's parameters.
        target_updater: the ``PolyakLagUpdate`` of theta1 and theta2.
        bellman: the Bellman updater whose data buffer and batch size it uses.
    Build it only where ``applies`` is true.
    """

    def __init__(self, loss: QTOptLoss, optimizer: ClippedAdam, target_updater: PolyakLagUpdate, bellman: BellmanUpdater):
        self.loss, self.optimizer, self.target_updater = loss, optimizer, target_updater
        self.network = network_of(loss.value_network)
        self.trunk = plain_trunk(self.network)  # how many of the critic's tensors are a state trunk's (DDPG's critic)
        self.buffer = bellman.data.online
        self.batch_size = bellman.batch_size
        # theta's, theta1's and theta2's tensors (plain_layers), looked up once: the optimizer, the target
        # updater and a checkpoint's load all write them in place (the optimizer and the target updater hold
        # them as well). 7 TensorDict reads each took 0.05 ms an update.
        self.theta = plain_layers(self.network, loss.value_network_params)
        self.theta1 = plain_layers(self.network, loss.target_value_network_params)
        self.theta2 = plain_layers(self.network, loss.lagged_value_network_params)
        self.smooth = loss.target_noise > 0
        self.search = loss.search  # (a memory or proposal search: the target's argmax; None: the kernel's CEM)
        self.source = torch.zeros(self.batch_size, dtype=torch.long)  # every row's data_source: online (0)
        self.twin = self.twin1 = None  # the twin critic's theta and Polyak target, where the loss has one
        if loss.twin:
            twin_network = network_of(loss.twin_value_network)
            self.twin = plain_layers(twin_network, loss.twin_value_network_params)
            self.twin1 = plain_layers(twin_network, loss.target_twin_value_network_params)
        trained = self.theta + (self.twin or [])
        by_identity = {id(p): i for i, p in enumerate(trained)}
        # where each of the optimizer's parameters is among plain_layers' tensors (theta's, then the twin's)
        self.order = [by_identity[id(p)] for p in optimizer.param_groups[0]["params"]]
        k = loss.tensor_keys
        self.keys = (k.observation, k.action, k.next_observation, k.reward, k.terminated)

    @staticmethod
    def applies(loss, optimizer, target_updater, bellman: BellmanUpdater, gpb: int) -> bool:
        """Whether ``PlainUpdate`` does what the general update would (see the module's docstring)."""
        network = network_of(loss.value_network)
        buffer = bellman.data.online
        # the target's argmax: the kernel's CEM (bf16 on an AMX CPU), or a memory / proposal search over any fast
        # backend's scorer of theta1 (what QTOptLoss.target_action calls)
        searched = type(loss.search) in (MemorySearch, ProposalSearch) and loss.backend.fast
        trunk = plain_trunk(network)  # (0: the MLP critic; > 0: DDPG's, searched only: the kernel takes the MLP)
        kernel = loss.search is None and loss.backend.plain_update and trunk == 0 and kernel_fits(network)
        if not (
            type(loss) is QTOptLoss and loss.n_step == 1 and loss.loss_function in ("huber", "mse")
            and trunk is not None
            and (searched or (kernel and loss.cem.refit == "clipped" and loss.cem.output == "best"))
            and isinstance(optimizer, ClippedAdam) and len(optimizer.param_groups) == 1
            and isinstance(target_updater, PolyakLagUpdate) and gpb == 1
            and bellman.holds_one_batch and not is_prioritized(bellman.training_buffer)
            and bellman.data.offline is None and type(buffer) is UniformReplay
            and type(buffer.sampler) is RandomSampler and type(buffer.storage) is LazyTensorStorage
            and not len(buffer.transform) and loss.action_low.device.type == "cpu"
        ):
            return False
        theta = {id(t) for t in plain_layers(network, loss.value_network_params)}
        if loss.twin:
            twin = network_of(loss.twin_value_network)
            if not (plain_trunk(twin) == trunk and (searched or kernel_fits(twin))):
                return False
            theta |= {id(t) for t in plain_layers(twin, loss.twin_value_network_params)}
        params = optimizer.param_groups[0]["params"]
        return len(theta) == len(params) and all(id(p) in theta for p in params)

    @torch.no_grad()
    def __call__(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One update; ``(loss, mean Q, mean target)`` of its batch, as the loss module reports them."""
        loss, cem = self.loss, self.loss.cem
        if self.search is None:
            batch = self.buffer.sample_columns(self.keys, self.batch_size)
        else:  # (the search remembers by slot)
            *batch, index = self.buffer.sample_columns(self.keys, self.batch_size, with_index=True)
        observation, action, next_observation, reward, terminated = batch
        reward, terminated = reward.reshape(-1), terminated.reshape(-1).float()

        # The Bellman targets: QTOptLoss.compute_target's (a* smoothed where target_noise > 0, the twin's Polyak
        # target in place of theta2 with a twin), on theta1's and theta2's (or the twin's) tensors.
        theta1 = self.theta1
        if self.search is None:
            scorer = fused_scorer(theta1[:-2], next_observation, *theta1[-2:])
            a_star, _ = scorer.maximize(loss.action_low, loss.action_high, cem.num_elites, cem.init_std,
                                        cem.std_floor, None, cem.num_iterations, cem.num_samples)
        else:  # QTOptLoss.target_action's search, its scorer of theta1 the backend's
            source = self.source if self.source.shape[0] == index.shape[0] else torch.zeros_like(index)
            with loss.params_in(loss.target_value_network_params):
                scorer = critic_scorer(self.network, next_observation, loss.backend)
                a_star = self.search.maximize(scorer, loss.action_low, loss.action_high, next_observation.shape[0],
                                              source, index, action, next_observation)
        if self.smooth:
            a_star = loss.smooth(a_star)
        q1 = plain_forward(theta1, next_observation, a_star, self.trunk)[0].squeeze(-1)
        q2 = plain_forward(self.theta2 if self.twin is None else self.twin1, next_observation, a_star, self.trunk)[0]
        target = clipped_double_q_target(reward, terminated, loss.gamma, q1, q2.squeeze(-1))

        # The gradient step: the loss's mean element loss (plus the twin's), its gradient written out.
        value, q, grads = self.gradients(self.theta, observation, action, target)
        if self.twin is not None:
            twin_value, _, twin_grads = self.gradients(self.twin, observation, action, target)
            value, grads = value + twin_value, grads + twin_grads
        self.optimizer.step_with([grads[i] for i in self.order])
        self.target_updater.step()
        return value, q.mean(), target.mean()

    @torch.no_grad()
    def gradients(self, theta, observation, action, target) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """The loss's value (the mean element loss), Q ``[B]`` and the gradient of the value with respect to
        ``theta``'s tensors (a critic's, in ``plain_layers``' order), for the batch ``observation``, ``action`` and
        its targets ``[B]``: backpropagation through the ReLU layers, written out."""
        loss, trunk = self.loss, self.trunk
        q, hidden = plain_forward(theta, observation, action, trunk)
        q = q.squeeze(-1)
        delta = q - target
        value = loss.element_loss(delta).mean()
        grad = (delta.clamp(-loss.kappa, loss.kappa) if loss.loss_function == "huber" else delta.clone())
        grad = grad.div_(delta.shape[0]).unsqueeze_(-1)  # d value / d q, [B, 1]
        features, hidden = hidden[: trunk // 2], hidden[trunk // 2:]  # the state trunk's outputs, the MLP's
        head = theta[trunk:]  # the MLP's tensors (the whole critic's but for DDPG's)
        inputs = features[-1] if trunk else observation  # what the MLP's state layer reads
        weights = head[3:-2:2]  # the torso's weights, first to last
        grads = [None] * len(head)
        grads[-2], grads[-1] = grad.t() @ hidden[-1], grad.sum(0)
        upstream = grad @ head[-2]  # d value / d (last hidden output)
        for layer in range(len(weights), 0, -1):  # torso layer l maps hidden[l - 1] to hidden[l]
            pre = torch.ops.aten.threshold_backward(upstream, hidden[layer], 0)
            grads[1 + 2 * layer], grads[2 + 2 * layer] = pre.t() @ hidden[layer - 1], pre.sum(0)
            upstream = pre @ weights[layer - 1]
        pre = torch.ops.aten.threshold_backward(upstream, hidden[0], 0)
        grads[0], grads[1], grads[2] = pre.t() @ inputs, pre.sum(0), pre.t() @ action
        trunk_grads = []
        for layer in range(trunk // 2 - 1, -1, -1):  # DDPG's trunk, last layer first: layer l maps features[l - 1]
            upstream = pre @ (head[0] if layer == trunk // 2 - 1 else theta[2 * layer + 2])
            pre = torch.ops.aten.threshold_backward(upstream, features[layer], 0)
            trunk_grads[:0] = [pre.t() @ (features[layer - 1] if layer else observation), pre.sum(0)]
        grads = trunk_grads + grads
        return value, q, grads
