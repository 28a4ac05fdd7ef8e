"""``QTOptLoss``: the QT-Opt critic loss with clipped double Q over lagged target networks, and TD3's stabilisers.

Three parameter sets of one critic (Kalashnikov et al. 2018, section 4.2):
- theta, the online critic, trained;
- theta1, a Polyak average of theta (``target_value_network_params``, stepped by ``PolyakLagUpdate``);
- theta2, a lagged copy of theta1, refreshed every ``lag`` updates (``lagged_value_network_params``).

The target is ``y = r + gamma * (1 - terminated) * min(Q_theta1, Q_theta2)(s', a*)`` with
``a* = CEM argmax_a Q_theta1(s', a)`` (``functional.clipped_double_q_target``). Truncation is not
termination: a truncated transition still bootstraps. The Bellman updater calls ``compute_target``; ``forward``
reuses a target already in the batch and computes one otherwise.

``compute_target`` is the one place the target's steps are written, for every critic (the distributional loss,
``objectives.quantile``, changes only what the two target critics return and how they are combined):

1. ``a* = argmax_a Q_theta1(s', a)``: a fresh CEM, or the search around each transition's remembered best action
   (``search``), and a learned proposal's (``search.kind=proposal``: the search then steps its proposal toward
   ``a*``);
2. smoothed (TD3's target smoothing, Fujimoto et al. 2018, section 5.3, when ``target_noise > 0``): ``a* +
   clip(N(0, sigma), -c, c)`` in half-widths of the box, clipped to the box, so that a narrow spike of the
   critic's error at the argmax does not pass into the target;
3. the two target critics' values there: theta1's and theta2's, or (``twin``) theta1's and an independent twin
   critic's Polyak target (its own initialisation, trained on the same targets; theta2's errors are theta1's a
   few hundred steps earlier, the twin's are its own);
4. combined with the discount: each transition's own ``discount`` (``gamma^m`` of an m-step return,
   ``stabilizers.n_step``) where the data carries one, else ``gamma``.

The stabilisers are off in vanilla QT-Opt (``stabilizers`` in ``conf/config.yaml``).

Noise: TorchRL losses run their forward under ``ExplorationType.DETERMINISTIC``, which would switch a
noisy critic's noise off. QT-Opt with noisy nets trains and bootstraps through the noisy weights
(Fortunato et al. 2017), so this loss samples under ``ExplorationType.RANDOM``; ``reset_noise``
resamples the noise of all three parameter sets and is called after every gradient step.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import NoisyLinear
from torchrl.objectives import LossModule, SoftUpdate

from qtopt_torchrl.fast import Backend
from qtopt_torchrl.modules.critic import network_of
from qtopt_torchrl.modules.cem import CEMConfig, cem_maximize, critic_scorer
from qtopt_torchrl.modules.search import MemorySearch, Proposal
from qtopt_torchrl.objectives.elements import element_loss
from qtopt_torchrl.objectives.functional import clipped_double_q_target
from qtopt_torchrl.objectives.params import params_in
from qtopt_torchrl.objectives.stabilizers import DISCOUNT_KEY, independent_copy


class QTOptLoss(LossModule):
    """QT-Opt critic loss (Huber, MSE or PAL element loss), writing ``td_error`` for priorities.

    Args:
        critic: a scalar critic: a TensorDict module from ``modules.make_critic``, or its network.
        action_low, action_high: action bounds ``[A]`` for the target CEM.
        cem: CEM hyper-parameters of the target maximisation.
        gamma: discount.
        loss_function: an element loss's name (``objectives.elements``: ``huber``, ``mse``, ``pal``).
        kappa: Huber / PAL threshold between the quadratic and the linear (power) branch.
        pal_alpha: PAL's exponent (Fujimoto et al.: 0.4; the paper: 0.5).
        precision: ``auto|fp32|bf16``, dtype the target CEM scores candidates in where no ``backend`` is given (the
            reference backend's, chosen for the CPU); the chosen action is always re-scored in fp32 by both target
            critics.
        search: the target's maximiser where it is not a fresh CEM (``modules.search.MemorySearch``: around the
            best action remembered for each transition; ``ProposalSearch``: and a learned proposal's, trained by its
            own optimizer: its parameters are not among ``parameters()``); ``None``: the CEM of ``cem``.
        target_noise: std of the Gaussian added to the target's ``a*``, in half-widths of the box (0: none).
        target_noise_clip: the noise is clipped to +-this many half-widths before the action is clipped to the box.
        twin: train an independent second critic; the target's minimum is over both critics' Polyak targets.
        n_step: the data's n-step horizon (``stabilizers.n_step``): above 1 the transitions carry their own
            ``discount``, which ``discount`` reads.
        backend: what computes the target CEM's scores and the critic's passes (``fast.Backend``: the run's,
            ``Backend.from_config``); ``None``: the reference, the modules' own passes, in ``precision``'s dtype
            (``Backend.reference``).
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read and written; change them with ``set_keys``."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")
        reward: NestedKey = ("next", "reward")
        terminated: NestedKey = ("next", "terminated")
        value: NestedKey = "state_action_value"
        target_value: NestedKey = "target_value"
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"
        # where each sample came from (the PER loop's routing of priorities: data.buffers.route_priorities)
        data_source: NestedKey = "data_source"
        data_index: NestedKey = "data_index"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    deterministic_sampling_mode = ExplorationType.RANDOM  # noisy critics keep their noise in the loss

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams
    twin_value_network: nn.Module  # (with twin=True)
    twin_value_network_params: TensorDictParams
    target_twin_value_network_params: TensorDictParams

    def __init__(
        self,
        critic: nn.Module,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        cem: CEMConfig = CEMConfig(),
        gamma: float = 0.99,
        loss_function: str = "huber",
        precision: str = "fp32",
        kappa: float = 1.0,
        pal_alpha: float = 0.4,
        search: MemorySearch | None = None,
        target_noise: float = 0.0,
        target_noise_clip: float = 0.5,
        twin: bool = False,
        n_step: int = 1,
        backend: Backend | None = None,
    ):
        super().__init__()
        element_loss(loss_function)  # (a ValueError naming the registered ones)
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"loss.gamma must be in [0, 1], got {gamma}")
        if target_noise < 0 or target_noise_clip < 0:
            raise ValueError(
                f"stabilizers.target_noise={target_noise} and target_noise_clip={target_noise_clip} must be >= 0"
            )
        self._set_in_keys()
        self.convert_to_functional(critic, "value_network", create_target_params=True)
        # theta2: a lagged copy of theta1, held as buffers (never trained, never Polyak-stepped).
        # (read through _modules: the public attribute warns until a target updater is attached)
        self.lagged_value_network_params = TensorDictParams(
            self._modules["target_value_network_params"].data.clone(), no_convert=True
        )
        self.register_buffer("action_low", torch.as_tensor(action_low, dtype=torch.float32).flatten())
        self.register_buffer("action_high", torch.as_tensor(action_high, dtype=torch.float32).flatten())
        self.cem = cem
        self.gamma = gamma
        self.loss_function = loss_function
        self.precision = precision
        self.backend = backend if backend is not None else Backend.reference(precision)
        self.kappa = kappa
        self.pal_alpha = pal_alpha
        self.search = search
        self.target_noise, self.target_noise_clip, self.twin = float(target_noise), float(target_noise_clip), twin
        self.n_step = int(n_step)
        if twin:  # its own parameters (trained) and a Polyak target (stepped by the same target updater)
            self.convert_to_functional(independent_copy(critic), "twin_value_network", create_target_params=True)

    def _set_in_keys(self):
        k = self.tensor_keys
        self.in_keys = [k.observation, k.action, k.next_observation, k.reward, k.terminated]
        self.out_keys = ["loss_value", "q_mean", "target_mean"]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    def named_parameters(self, prefix: str = "", recurse: bool = True):
        """The critics' trained parameters (LossModule's: theta and a twin's, not the targets), not the target
        search's: a proposal (``search.kind=proposal``) has its own optimizer and state (``modules.search``)."""
        search = f"{prefix}.search." if prefix else "search."
        for name, param in super().named_parameters(prefix=prefix, recurse=recurse):
            if not name.startswith(search):
                yield name, param

    @property
    def proposal(self) -> Proposal | None:
        """The target search's learned proposal (``search.kind=proposal``), which the acting CEM may start at
        (``cem.start=proposal``); ``None`` without one."""
        return getattr(self.search, "proposal", None)

    @property
    def element_form(self):
        """The element loss ``loss_function`` names (``objectives.elements``)."""
        return element_loss(self.loss_function)

    def element_loss(self, delta: torch.Tensor) -> torch.Tensor:
        """Per-sample loss of TD errors ``[B]`` (for PAL, before its ``1 / lambda``)."""
        return self.element_form.element(delta, self.kappa, self.pal_alpha)

    def reduce(self, element: torch.Tensor, delta: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
        """The scalar loss: importance-weighted mean, or (PAL) the mean divided by the normaliser ``lambda``."""
        normaliser = self.element_form.normaliser
        lam = None if normaliser is None else normaliser(delta, self.kappa, self.pal_alpha)
        return weighted_mean(element, weight, lam, self.loss_function)

    def params_in(self, params: TensorDictParams):
        """``params`` (theta, theta1 or theta2) in ``value_network`` for the ``with`` block: what
        ``params.to_module(value_network)`` does, at a third of its cost (``objectives.params.params_in``)."""
        return params_in(self.value_network, params, self.__dict__.setdefault("_slots", {}))

    @torch.no_grad()
    def reset_noise(self) -> None:
        """Resample the noise of every ``NoisyLinear`` in theta, theta1 and theta2 (no-op without)."""
        noisy = [m for m in network_of(self.value_network).modules() if isinstance(m, NoisyLinear)]
        if not noisy:
            return
        for params in (
            self.value_network_params, self.target_value_network_params, self.lagged_value_network_params
        ):
            with self.params_in(params):
                for layer in noisy:
                    layer.reset_noise()

    def q(self, network: nn.Module, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``Q [B]`` of ``network`` at its current parameters (``params_in``), as the backend computes it
        (``fast.Backend.q``: a fast one's on plain tensors for a plain critic)."""
        return self.backend.q(network, observation, action).squeeze(-1)

    def target_inputs(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What a target reads of a batch: ``(next observation [B, obs], reward [B], terminated [B] as float)``."""
        k = self.tensor_keys
        reward = tensordict.get(k.reward).reshape(-1)
        return tensordict.get(k.next_observation), reward, tensordict.get(k.terminated).reshape(-1).float()

    def target_action(self, next_obs: torch.Tensor, tensordict: TensorDictBase | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``a* = CEM argmax_a score_theta1(s', a)`` ``[B, A]`` and, where the compiled target CEM ran
        (``fast.Backend.compiled_target_cem``), theta1's fp32 ``Q(s', a*)`` ``[B]`` with it (else ``None``). Call
        it with theta1 in the network (``params_in``), under ``ExplorationType.RANDOM``. With a ``search``, its
        argmax instead, around what it remembers of the transitions of ``tensordict`` (by ``data_source`` and
        ``data_index``), and from its proposal's actions at ``next_obs`` (``search.kind=proposal``)."""
        network, backend = network_of(self.value_network), self.backend
        low, high = self.action_low, self.action_high
        if self.search is not None:
            k = self.tensor_keys
            source = None if tensordict is None else tensordict.get(k.data_source, None)
            index = None if tensordict is None else tensordict.get(k.data_index, None)
            action = None if tensordict is None else tensordict.get(k.action, None)
            scorer = critic_scorer(network, next_obs, backend)
            a_star = self.search.maximize(scorer, low, high, next_obs.shape[0], source, index, action, next_obs)
            return a_star, None
        compiled = backend.compiled_target_cem(network, next_obs, low, high, self.cem, cem_maximize)
        if compiled is not None:
            return compiled
        return cem_maximize(critic_scorer(network, next_obs, backend), low, high, next_obs.shape[0], self.cem)[0], None

    def smooth(self, action: torch.Tensor) -> torch.Tensor:
        """``action`` plus clipped Gaussian noise (half-widths of the box), clipped to the box (step 2)."""
        if self.target_noise == 0.0:
            return action
        half = (self.action_high - self.action_low) / 2
        noise = (torch.randn_like(action) * self.target_noise).clamp_(-self.target_noise_clip, self.target_noise_clip)
        return torch.maximum(torch.minimum(action + noise * half, self.action_high), self.action_low)

    def twin_q(self, observation: torch.Tensor, action: torch.Tensor, params) -> torch.Tensor:
        """The twin critic's ``Q [B]`` under ``params`` (its theta or its Polyak target)."""
        with set_exploration_type(ExplorationType.RANDOM), params.to_module(self.twin_value_network):
            return self.q(network_of(self.twin_value_network), observation, action)

    def discount(self, tensordict: TensorDictBase) -> torch.Tensor | float:
        """``gamma``, or each transition's own ``discount`` (``gamma^m`` of an m-step return) where stored."""
        discount = tensordict.get(DISCOUNT_KEY, None)
        return self.gamma if discount is None else discount.reshape(-1).to(torch.float32)

    @torch.no_grad()
    def compute_target(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The Bellman target of a batch of transitions (no gradient): ``y [B]`` here (``[B, N']`` samples for a
        distributional critic), in the module docstring's four steps."""
        next_obs, reward, terminated = self.target_inputs(tensordict)
        with set_exploration_type(ExplorationType.RANDOM):
            with self.params_in(self.target_value_network_params):
                a_star, first = self.target_action(next_obs, tensordict)  # 1. (theta1's Q with it, where known)
                action = self.smooth(a_star)  # 2.
            if action is not a_star:
                first = None  # (theta1's Q at a* is not its Q at the smoothed action)
            first, second = self.target_values(next_obs, action, first)  # 3.
        return self.combine(reward, terminated, self.discount(tensordict), first, second)  # 4.

    def target_values(self, next_obs: torch.Tensor, action: torch.Tensor, q1: torch.Tensor | None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """Step 3: the two target critics' ``Q [B]`` at ``action``: theta1's (``q1`` where the search already
        scored it in fp32) and theta2's, or the twin's Polyak target's."""
        network = network_of(self.value_network)
        if q1 is None:
            with self.params_in(self.target_value_network_params):
                q1 = self.q(network, next_obs, action)  # fp32 re-score of the chosen action
        if self.twin:
            return q1, self.twin_q(next_obs, action, self.target_twin_value_network_params)
        with self.params_in(self.lagged_value_network_params):
            return q1, self.q(network, next_obs, action)

    @staticmethod
    def combine(reward, terminated, discount, first, second) -> torch.Tensor:
        """Step 4: ``r + discount (1 - terminated) min(first, second)`` (``functional.clipped_double_q_target``)."""
        return clipped_double_q_target(reward, terminated, discount, first, second)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        target = tensordict.get(k.target_value, None)
        if target is None:
            target = self.compute_target(tensordict)
            if self.twin:  # (one target for both critics)
                tensordict.set(k.target_value, target)
        target = target.reshape(-1)
        with self.params_in(self.value_network_params):
            q = self.q(network_of(self.value_network), tensordict.get(k.observation), tensordict.get(k.action))
        delta = q - target
        element = self.element_loss(delta)  # [B]
        weight = tensordict.get(k.priority_weight, None)
        loss = self.reduce(element, delta, weight)
        tensordict.set(k.value, q.detach().unsqueeze(-1))
        # Priority = element-wise loss magnitude (Rainbow's choice, followed by the paper).
        tensordict.set(k.priority, element.detach().abs().unsqueeze(-1))
        if self.twin:  # the twin's loss on the same target (its errors do not set the priorities)
            twin_q = self.twin_q(tensordict.get(k.observation), tensordict.get(k.action), self.twin_value_network_params)
            twin_delta = twin_q - target
            loss = loss + self.reduce(self.element_loss(twin_delta), twin_delta, weight)
        return TensorDict(
            {"loss_value": loss, "q_mean": q.detach().mean(), "target_mean": target.mean()}, batch_size=[]
        )


def weighted_mean(element: torch.Tensor, weight: torch.Tensor | None, lam: torch.Tensor | None = None,
                  name: str = "") -> torch.Tensor:
    """``mean(w_i l_i)`` of per-sample losses ``[B]`` (``mean(l_i)`` without weights), or, for an element loss
    with a normaliser (PAL), ``mean(l_i) / lam``, refusing importance weights (it would correct twice)."""
    if lam is not None:
        if weight is not None:
            raise ValueError(f"loss.name={name} already corrects for prioritization: use it with uniform replay")
        return element.mean() / lam
    return (element * weight.reshape(-1)).mean() if weight is not None else element.mean()


class PolyakLagUpdate(SoftUpdate):
    """QT-Opt's two target networks: theta1 <- Polyak(theta1, theta); every ``lag`` steps theta2 <- theta1.

    Args:
        loss_module: a ``QTOptLoss`` (or any loss with ``lagged_value_network_params``).
        tau: Polyak step size, ``theta1 <- (1 - tau) theta1 + tau theta`` (QT-Opt: 1e-4).
        lag: gradient steps between refreshes of theta2 from theta1 (QT-Opt: ~6000).
    """

    def __init__(self, loss_module: LossModule, *, tau: float, lag: int):
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"target.tau must be in (0, 1], got {tau}")
        if lag < 1:
            raise ValueError(f"target.lag must be >= 1, got {lag}")
        super().__init__(loss_module, tau=tau)
        self.lag = lag
        self.counter = 0
        self._pairs = None  # (theta1 tensors, theta tensors), gathered at the first step
        loss_module.lagged_value_network_params.data.copy_(loss_module.target_value_network_params.data)

    def step(self) -> None:
        # One foreach lerp over all parameters: SoftUpdate.step looks each one up in a TensorDict and
        # lerps it alone, 0.33 ms a step at QT-Opt's sizes against 0.04 ms.
        if not self.initialized:
            super().step()  # raises its "must be initialized" error
        if self._pairs is None:
            items = list(self._sources.items(include_nested=True, leaves_only=True))
            self._pairs = ([self._targets.get(_target_key(key)).data for key, _ in items], [p.data for _, p in items])
        targets, sources = self._pairs
        torch._foreach_lerp_(targets, sources, 1 - self.eps)
        self.counter += 1
        if self.counter % self.lag == 0:
            self.loss_module.lagged_value_network_params.data.copy_(
                self.loss_module.target_value_network_params.data
            )


def _target_key(key):
    """SoftUpdate's name of the target entry of a source key: ``target_`` before its first part."""
    return (f"target_{key[0]}", *key[1:]) if isinstance(key, tuple) else f"target_{key}"
