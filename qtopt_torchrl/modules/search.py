"""The Bellman target's max over actions, remembered per transition (``search.kind=memory``).

QT-Opt runs a fresh CEM for every transition of every Bellman batch: 64 samples x 2-3 rounds per next state,
more than 99% of the critic evaluations of a run at one update per frame. Yet a transition is sampled again and
again over a run (a 300k buffer at batch 256 and one update per frame: a few hundred times), and its next state's
argmax moves little between two of its samples, because the critic moves little. ``MemorySearch`` keeps, for
every transition of the data buffers, the best action its last target found, and each new target searches
around it:

    candidates of next state s' (box units, u in [-1, 1]^A):
        u_mem                                    the remembered best (where there is one)
        clip(u_mem + local_std * N(0, I)), x local_samples    a local search around it
        U[-1, 1]^A, x uniform_samples            coverage of the whole box (and the start where none is remembered)
    a* = the best candidate under theta1, remembered for the next time this transition is sampled

so the search is a stochastic hill climb spread over the transition's samples (a CEM whose rounds are its
visits), plus a global random search. With 1 + 8 + 4 candidates it scores 13 actions per next state against the
tuned CEM's 192. The memory is indexed like the priorities, by ``data_source`` and ``data_index`` (it grows to the
largest slot seen: 4 bytes an action dimension a transition); a slot the online buffer overwrites is forgotten
(``forget``); a batch without those keys (a loss called on a bare batch)
searches without memory. The memory is part of the loss's state (checkpoints, exact resume).

Whether the remembered argmax is as good a target as a fresh CEM is the study of ``docs/learning.md``; the
paper's recipe keeps the CEM (``search.kind=cem``).

``ProposalSearch`` (``search.kind=proposal``) adds a learned proposal, Amortized Q-learning's (Van de Wiele et al.
2020): a network ``mu_phi(s)`` (an MLP, ReLU, tanh into box units) trained toward the search's best actions, so that
the search of a state starts where the searches of similar states ended, and the acting CEM can start there too
(``cem.start=proposal``, ``modules.cem.CEMActor``):

    candidates of next state s' (box units):
        u_mem                                    the remembered best (as MemorySearch; where none, its start)
        mu_phi(s')                               the proposal's action
        clip(mu_phi(s') + local_std * N(0, I)), x local_samples    a local search around it
        U[-1, 1]^A, x uniform_samples            coverage of the whole box
    a* = the best candidate under theta1 (one scoring call), remembered as MemorySearch remembers; then
    one Adam step (lr proposal_lr) on mean ||mu_phi(s') - u*||^2, u* = a* in box units (detached)

so the proposal is a regression onto the search's argmax, and the search a hill climb around both the transition's
memory and the proposal's generalisation across states. Its parameters and its Adam state are the search's state
(the loss's: checkpoints, exact resume); they are not among the loss's ``parameters()`` (the critic's optimizer
does not step them).
"""
from __future__ import annotations

import copy

import torch
from torch import nn

# (the search block's dataclass and options live in the torch-free settings, which config.validate reads)
from qtopt_torchrl.settings import SEARCH_KINDS as KINDS, SEARCH_STARTS as STARTS, SearchConfig  # noqa: F401


class MemorySearch(nn.Module):
    """The target's argmax, searched around the best action remembered for each transition.

    Args:
        config: the search's sizes (``SearchConfig``).
        action_dim: A.
    """

    def __init__(self, config: SearchConfig, action_dim: int):
        super().__init__()
        self.config = config
        self.action_dim = action_dim
        # by data_source, the remembered best action of each slot (box units; NaN: none yet), grown as slots are seen
        self.memory = [torch.empty(0, action_dim), torch.empty(0, action_dim)]

    def forget(self, source: int, index: torch.Tensor) -> None:
        """Slots ``index`` of buffer ``source`` hold new transitions: nothing is remembered for them."""
        index = index.reshape(-1).cpu()
        memory = self.memory[source]
        index = index[index < memory.shape[0]]
        memory[index] = float("nan")

    def _rows(self, source: int, size: int) -> torch.Tensor:
        """The memory of ``source``, at least ``size`` rows (new rows NaN; doubling, so growth is amortised)."""
        memory = self.memory[source]
        if memory.shape[0] < size:
            grown = torch.full((max(size, 2 * memory.shape[0]), self.action_dim), float("nan"))
            grown[: memory.shape[0]] = memory
            self.memory[source] = memory = grown
        return memory

    def _parts(self, source, index):
        """``(data_source, rows of the batch, their slots)`` for each source present in the batch; ``rows`` is
        ``None`` where the whole batch is of one source (online data only: every batch of the lean recipes)."""
        source, index = source.reshape(-1).cpu(), index.reshape(-1).cpu()
        if source.numel() and bool((source == source[0]).all()):
            yield int(source[0]), None, index
            return
        for s in source.unique().tolist():
            rows = (source == s).nonzero().squeeze(-1)
            yield s, rows, index[rows]

    def remembered(self, source: torch.Tensor | None, index: torch.Tensor | None, batch_size: int) -> torch.Tensor:
        """The remembered actions ``[B, A]`` of a batch's transitions (NaN rows: none)."""
        if source is not None and index is not None:
            parts = list(self._parts(source, index))
            if len(parts) == 1 and parts[0][1] is None and parts[0][2].numel() == batch_size:  # (one source)
                s, _, slots = parts[0]
                return self._rows(s, int(slots.max()) + 1).index_select(0, slots)
        out = torch.full((batch_size, self.action_dim), float("nan"))
        if source is not None and index is not None:
            for s, rows, slots in parts:
                out[slice(None) if rows is None else rows] = self._rows(s, int(slots.max()) + 1)[slots]
        return out

    def remember(self, source: torch.Tensor | None, index: torch.Tensor | None, u: torch.Tensor) -> None:
        """Remember ``u [B, A]`` (box units) for the batch's transitions."""
        if source is None or index is None:
            return
        u = u.detach().float().cpu()
        for s, rows, slots in self._parts(source, index):
            self._rows(s, int(slots.max()) + 1)[slots] = u if rows is None else u[rows]

    def _uniform_and_memory(self, low, high, batch_size, source, index, action):
        """``(uniform draws [B, U, A], the remembered action or, where none, the start [B, A])``, box units."""
        c, device, dtype = self.config, low.device, low.dtype
        mid, half = (high + low) / 2, (high - low) / 2
        remembered = self.remembered(source, index, batch_size).to(device=device, dtype=dtype)  # [B, A]
        known = ~remembered.isnan().any(-1, keepdim=True)  # [B, 1]
        uniform = torch.rand(batch_size, c.uniform_samples, self.action_dim, device=device, dtype=dtype) * 2 - 1
        if c.start == "action" and action is not None:
            start = ((action.reshape(batch_size, -1).to(dtype) - mid) / half).clamp_(-1.0, 1.0)
        elif c.uniform_samples:  # (the first uniform draw stands in for the memory)
            start = uniform[:, 0]
        else:  # (start=action called without the actions: a draw of its own)
            start = torch.rand(batch_size, self.action_dim, device=device, dtype=dtype) * 2 - 1
        return uniform, torch.where(known, remembered, start)

    def _local(self, centre: torch.Tensor) -> torch.Tensor:
        """``local_samples`` draws around ``centre [B, A]`` (std ``local_std``), clipped to the box: ``[B, L, A]``."""
        c = self.config
        local = torch.randn(centre.shape[0], c.local_samples, self.action_dim, device=centre.device, dtype=centre.dtype)
        return torch.add(centre.unsqueeze(1), local, alpha=c.local_std).clamp_(-1.0, 1.0)

    def _best(self, score, low, high, u: torch.Tensor, source, index) -> torch.Tensor:
        """The best of the candidates ``u [B, S, A]`` under ``score`` (one call), remembered: ``[B, A]``, box units."""
        mid, half = (high + low) / 2, (high - low) / 2
        scores = score(torch.addcmul(mid, half, u)).float()  # [B, S]
        best = scores.argmax(dim=-1)
        best_u = u.gather(1, best.view(-1, 1, 1).expand(-1, 1, self.action_dim)).squeeze(1)  # [B, A]
        self.remember(source, index, best_u)
        return best_u

    @torch.no_grad()
    def maximize(self, score, low: torch.Tensor, high: torch.Tensor, batch_size: int,
                 source: torch.Tensor | None = None, index: torch.Tensor | None = None,
                 action: torch.Tensor | None = None, observation: torch.Tensor | None = None) -> torch.Tensor:
        """``a* [B, A]``: the best of the candidates (module docstring) under ``score`` (``[B, S, A] -> [B, S]``),
        remembered for the transitions ``(source, index)`` (``None``: a search without memory); ``action``
        ``[B, A]``, the transitions' own actions, is where ``start=action`` starts. ``observation`` (the next
        states) is ``ProposalSearch``'s; this search does not read it."""
        uniform, centre = self._uniform_and_memory(low, high, batch_size, source, index, action)
        local = self._local(centre)
        u = torch.cat([centre.unsqueeze(1), local, uniform], dim=1)  # [B, S, A]
        best_u = self._best(score, low, high, u, source, index)
        return torch.addcmul((high + low) / 2, (high - low) / 2, best_u)

    # the memory goes with the loss's state_dict (checkpoints): its rows, by source
    def get_extra_state(self):
        return {"memory": [m.clone() for m in self.memory]}

    def set_extra_state(self, state):
        self.memory = [m.clone() for m in state["memory"]]


class Proposal(nn.Module):
    """``mu_phi(s)``: an MLP (ReLU) from the observation to the action box, through tanh, in box units
    (``u`` in [-1, 1]^A; the action is ``centre + half-width * u``).

    Args:
        observation_dim, action_dim: its input and output sizes.
        hidden: hidden layer sizes.
    """

    def __init__(self, observation_dim: int, action_dim: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        layers: list[nn.Module] = []
        for n_in, n_out in zip((observation_dim, *hidden[:-1]), hidden):
            layers += [nn.Linear(n_in, n_out), nn.ReLU()]
        self.net = nn.Sequential(*layers, nn.Linear(hidden[-1], action_dim), nn.Tanh())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.net(observation)

    def plain_forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """``mu_phi(observation)`` ``[B, A]`` without autograd, with each layer's input (the observation, then each
        hidden output) for ``plain_gradients``: the module's ops, one ``addmm`` a layer, so the same values."""
        layers = [m for m in self.net if type(m) is nn.Linear]
        x, inputs = observation, []
        for i, layer in enumerate(layers):
            inputs.append(x)
            x = torch.addmm(layer.bias, x, layer.weight.t())
            x = x.relu_() if i < len(layers) - 1 else x.tanh_()
        return x, inputs

    def plain_gradients(self, proposed: torch.Tensor, inputs: list[torch.Tensor], grad: torch.Tensor
                        ) -> list[torch.Tensor]:
        """The gradients of a loss with respect to the parameters (``parameters()``' order), from its gradient
        ``grad [B, A]`` with respect to the output ``proposed`` of ``plain_forward`` (and its ``inputs``):
        backpropagation written out with autograd's own ops (``tanh_backward``, ``threshold_backward``, and its
        matmuls for a linear layer's weight, bias and input), so the gradients are autograd's."""
        layers = [m for m in self.net if type(m) is nn.Linear]
        grads: list[torch.Tensor] = [None] * (2 * len(layers))  # type: ignore[list-item]
        pre = torch.ops.aten.tanh_backward(grad, proposed)
        for i in range(len(layers) - 1, -1, -1):
            grads[2 * i], grads[2 * i + 1] = pre.t() @ inputs[i], pre.sum(0)
            if i:
                pre = torch.ops.aten.threshold_backward(pre @ layers[i].weight, inputs[i], 0)
        return grads


class ProposalSearch(MemorySearch):
    """``MemorySearch`` plus a learned proposal (``search.kind=proposal``; the module docstring).

    Args:
        config: the search's sizes (``SearchConfig``), the proposal's layers and learning rate.
        action_dim: A.
        observation_dim: the proposal's input size.
    """

    def __init__(self, config: SearchConfig, action_dim: int, observation_dim: int):
        super().__init__(config, action_dim)
        self.proposal = Proposal(observation_dim, action_dim, config.proposal_hidden)
        # (torch's fused Adam kernel, called directly: the proposal's step cost 1.2 ms of the lean_late update's 7.7 ms
        # through Adam's generic step, on one thread of a 2-core AVX2 EPYC)
        from qtopt_torchrl.objectives.optim import ClippedAdam  # (here: the objectives package imports this module)

        self.optimizer = ClippedAdam(self.proposal.parameters(), lr=config.proposal_lr, fused=True)

    def fit(self, observation: torch.Tensor, target: torch.Tensor, proposed: torch.Tensor | None = None) -> torch.Tensor:
        """One Adam step on ``mean ||mu_phi(observation) - target||^2`` (``target [B, A]`` in box units, detached);
        ``proposed``: ``mu_phi(observation)`` already computed with its graph. Returns the loss before the step."""
        with torch.enable_grad():
            if proposed is None:
                proposed = self.proposal(observation)
            loss = (proposed - target.detach().to(proposed.dtype)).square().mean()
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        self.optimizer.step()
        return loss.detach()

    @torch.no_grad()
    def maximize(self, score, low: torch.Tensor, high: torch.Tensor, batch_size: int,
                 source: torch.Tensor | None = None, index: torch.Tensor | None = None,
                 action: torch.Tensor | None = None, observation: torch.Tensor | None = None) -> torch.Tensor:
        """``a* [B, A]`` as ``MemorySearch.maximize``, over the candidates of the module docstring, the proposal's at
        the next states ``observation [B, obs]`` among them; then the proposal's step toward ``a*``."""
        if observation is None:
            raise ValueError("search.kind=proposal searches from the proposal's action at each next state: pass "
                             "the next observations (observation=...)")
        observation = observation.reshape(batch_size, -1)
        plain = self._plain()
        if plain:  # (its pass and step on plain tensors: fit's arithmetic without autograd's graph)
            proposed, inputs = self.proposal.plain_forward(observation)
        else:
            with torch.enable_grad():
                proposed = self.proposal(observation)  # [B, A], its graph kept for the step
        uniform, remembered = self._uniform_and_memory(low, high, batch_size, source, index, action)
        mu = proposed.detach().to(low.dtype)
        local = self._local(mu)
        u = torch.cat([remembered.unsqueeze(1), mu.unsqueeze(1), local, uniform], dim=1)  # [B, S, A]
        best_u = self._best(score, low, high, u, source, index)
        if plain:
            self.plain_fit(proposed, inputs, best_u)
        else:
            self.fit(observation, best_u, proposed)
        return torch.addcmul((high + low) / 2, (high - low) / 2, best_u)

    def _plain(self) -> bool:
        """Whether the step may run on plain tensors (``plain_fit``): the proposal is ``Proposal``'s fp32 MLP of
        linear layers, ReLUs and the tanh, and its optimizer ``ClippedAdam`` or the plain ``torch.optim.Adam`` of its parameters, with
        no hooks on them (what ``fit``'s ``backward`` would run) nor on its modules, whose ``forward`` is their
        class's (what the module's pass would call). (Its structure is read once; the hooks at every call.)"""
        proposal, optimizer = self.proposal, self.optimizer
        cached = self.__dict__.get("_plain_structure")
        if cached is None or cached[0] is not proposal or cached[1] is not optimizer:
            from qtopt_torchrl.objectives.optim import ClippedAdam

            net, params = proposal.net, list(proposal.parameters())
            fits = (
                type(proposal) is Proposal and type(optimizer) in (torch.optim.Adam, ClippedAdam)
                and len(optimizer.param_groups) == 1
                and all(type(m) in (nn.Linear, nn.ReLU) for m in net[:-1]) and type(net[-1]) is nn.Tanh
                and all(p.dtype == torch.float32 for p in params)
            )
            cached = self._plain_structure = (proposal, optimizer, fits, list(proposal.modules()), params)
        _, _, fits, modules, params = cached
        return (
            fits and len(optimizer.param_groups[0]["params"]) == len(params)
            and all(a is b for a, b in zip(optimizer.param_groups[0]["params"], params))
            and not any(m._forward_hooks or m._forward_pre_hooks or "forward" in m.__dict__ for m in modules)
            and all(p.requires_grad and not p._backward_hooks and not getattr(p, "_post_accumulate_grad_hooks", None)
                    for p in params)
        )

    @torch.no_grad()
    def plain_fit(self, proposed: torch.Tensor, inputs: list[torch.Tensor], target: torch.Tensor) -> torch.Tensor:
        """``fit``'s step from ``Proposal.plain_forward``'s output and inputs: the loss's gradient ``2 (mu - u*) /
        (B A)`` (autograd's: ``mean``'s and ``square``'s scalings are powers of two for the recipes' sizes, and exact
        either way as autograd orders them), backpropagated by ``Proposal.plain_gradients``, then the optimizer's
        step with those gradients. Returns the loss before the step."""
        diff = proposed - target.to(proposed.dtype)
        loss = diff.square().mean()
        grad = diff * 2 * (1 / diff.numel())  # (PowBackward's grad * (2 * diff), MeanBackward's grad / numel)
        grads = self.proposal.plain_gradients(proposed, inputs, grad)
        if hasattr(self.optimizer, "step_with"):  # (ClippedAdam: torch's fused kernel, called directly)
            self.optimizer.step_with(grads)
            return loss
        params = self.optimizer.param_groups[0]["params"]
        for p, g in zip(params, grads):
            p.grad = g
        self.optimizer.step()
        for p in params:
            p.grad = None
        return loss

    # the proposal's Adam state goes with the memory (its parameters are in the state_dict already)
    def get_extra_state(self):
        return {**super().get_extra_state(), "optimizer": copy.deepcopy(self.optimizer.state_dict())}

    def set_extra_state(self, state):
        super().set_extra_state(state)
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
