"""``PlainUpdate`` (``fast/update.py``): the default configuration's update on plain tensors is the general
update, sample for sample and parameter for parameter."""
import copy

import pytest
import torch
from tensordict import TensorDict

from qtopt_torchrl.bellman import BellmanUpdater
from qtopt_torchrl.data import make_data_buffer, make_training_buffer
from qtopt_torchrl.data.buffers import PERConfig
from qtopt_torchrl.modules import CEMConfig, LateActionCritic, MLPCritic, QRCritic
from qtopt_torchrl.fast import Backend
from qtopt_torchrl.fast import kernel as fused
from qtopt_torchrl.modules.critic import critic_module
from qtopt_torchrl.modules.search import MemorySearch, ProposalSearch, SearchConfig
from qtopt_torchrl.objectives import ClippedAdam, PolyakLagUpdate, QTOptLoss, QuantileQTOptLoss
from qtopt_torchrl.fast.update import PlainUpdate

needs_kernel = pytest.mark.skipif(fused._library() is None, reason="the plain update needs the fused AMX kernel")
OBS, ACT, BATCH = 9, 2, 64
FAST = Backend.choose("auto", "cpu")  # the trainer's backend of the default configuration here


def _transitions(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(n, OBS, generator=g),
            "action": torch.rand(n, ACT, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(n, OBS, generator=g),
                "reward": torch.randn(n, 1, generator=g) * 5,
                "terminated": torch.rand(n, 1, generator=g) < 0.1,
                "truncated": torch.zeros(n, 1, dtype=torch.bool),
                "done": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def _parts(loss_function="huber", critic=None, per=None, loss_cls=QTOptLoss, backend=FAST, **loss_kwargs):
    """A loss, its optimizer, target updater and Bellman updater over 1,000 stored transitions, all from seed 0;
    the critic a TensorDict module and the loss on the default configuration's backend, as the trainer builds them
    (``make_critic``, ``Backend.from_config``)."""
    torch.manual_seed(0)
    critic = critic_module(critic or MLPCritic(OBS, ACT, [64, 48]))
    loss = loss_cls(critic, -torch.ones(ACT), torch.ones(ACT), cem=CEMConfig(), loss_function=loss_function,
                    precision="auto", kappa=0.5, backend=backend, **loss_kwargs)
    updater = PolyakLagUpdate(loss, tau=0.2, lag=2)
    optimizer = ClippedAdam(loss.parameters(), lr=1e-3, max_grad_norm=1.0, fused=True)
    data = make_data_buffer(1000, BATCH, per=per)
    data.extend(_transitions(1000))
    bellman = BellmanUpdater(loss, data, make_training_buffer(BATCH, BATCH), BATCH)
    return loss, optimizer, updater, bellman


def _general_update(loss, optimizer, updater, bellman):
    """The trainer's general update with gpb = 1 and the one-batch training buffer."""
    out = loss(bellman.update(push=False))
    optimizer.zero_grad(set_to_none=True)
    out["loss_value"].backward()
    optimizer.step()
    updater.step()
    return out["loss_value"].detach(), out["q_mean"], out["target_mean"]


def _state(loss):
    sets = [loss.value_network_params, loss.target_value_network_params, loss.lagged_value_network_params]
    if getattr(loss, "twin", False):
        sets += [loss.twin_value_network_params, loss.target_twin_value_network_params]
    return [t.detach().clone() for params in sets for t in params.values(True, True)]


STABILIZED = {  # QTOptLoss's stabiliser settings the plain update runs (issue 20's candidates)
    "smoothing": dict(target_noise=0.2),
    "twin": dict(twin=True),
    "twin+smoothing": dict(twin=True, target_noise=0.2, target_noise_clip=0.3),
}


@needs_kernel
@pytest.mark.parametrize("loss_function, stabilizers", [("huber", None), ("mse", None), *(
    ("huber", name) for name in STABILIZED)])
def test_the_plain_update_is_the_general_update(loss_function, stabilizers):
    """From the same state and seed, the plain update draws the same batch and CEM samples (and target noise),
    and leaves theta, theta1 and theta2 (and the twin's theta and target) where the general update does: after
    the first update to fp32 rounding (the backward's matmuls are autograd's, in another order), after three
    within 1e-4 of the parameters' scale (a rounding can move a bf16-scored CEM choice). The loss, mean Q and
    mean target it reports are the loss module's."""
    kwargs = {} if stabilizers is None else dict(**STABILIZED[stabilizers])
    general, plain = _parts(loss_function, **kwargs), _parts(loss_function, **kwargs)
    assert PlainUpdate.applies(*plain, gpb=1)
    step = PlainUpdate(plain[0], plain[1], plain[2], plain[3])
    for update in range(3):
        torch.manual_seed(100 + update)
        want = _general_update(*general)
        torch.manual_seed(100 + update)
        got = step()
        tolerance = 1e-5 if update == 0 else 1e-4
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, rtol=tolerance, atol=tolerance)
        for g, w in zip(_state(plain[0]), _state(general[0])):
            torch.testing.assert_close(g, w, rtol=tolerance, atol=tolerance * w.abs().max().item())
    assert plain[2].counter == general[2].counter == 3


@needs_kernel
@pytest.mark.parametrize("loss_function", ["huber", "mse"])
def test_its_gradients_are_autograds_through_the_loss_module(loss_function):
    """The written-out backward against autograd through ``QTOptLoss.forward``, every tensor of theta, on a
    critic of three hidden layers with targets large enough that the Huber loss is in both branches."""
    from qtopt_torchrl.fast.plain import plain_layers

    loss, optimizer, updater, bellman = _parts(loss_function, critic=MLPCritic(OBS, ACT, [64, 48, 32]))
    batch = bellman.sample()
    batch.set("target_value", torch.randn(BATCH) * 2)
    step = PlainUpdate(loss, optimizer, updater, bellman)
    value, q, grads = step.gradients(
        step.theta, batch["observation"], batch["action"], batch["target_value"])
    out = loss(batch)
    theta = plain_layers(loss.value_network.module, loss.value_network_params)
    want = torch.autograd.grad(out["loss_value"], theta)
    torch.testing.assert_close(value, out["loss_value"].detach(), rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(q, batch["state_action_value"].squeeze(-1), rtol=1e-6, atol=1e-6)
    for g, w in zip(grads, want):
        assert g.shape == w.shape
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-7)


@needs_kernel
def test_a_checkpoints_load_reaches_the_tensors_it_holds(tmp_path):
    """``PlainUpdate`` looks up theta's, theta1's and theta2's tensors and the storage's columns once. After a
    resume's loads (the loss's, optimizer's and target updater's state dicts, the data buffer's folder), made
    after it was built and after it had updated, it updates the loaded state as the general update does."""
    source = _parts()
    for _ in range(2):
        _general_update(*source)
    source[3].data.online.extend(_transitions(300, seed=7))  # the loaded buffer holds other transitions
    source[3].data.online.dumps(tmp_path / "data")
    general, plain = _parts(), _parts()
    step = PlainUpdate(*plain)
    step()  # (its batch columns and tensors in use before the load)
    for loss, optimizer, updater, bellman in (general, plain):  # (copies, as a checkpoint's file gives)
        loss.load_state_dict(copy.deepcopy(source[0].state_dict()))
        optimizer.load_state_dict(copy.deepcopy(source[1].state_dict()))
        updater.load_state_dict(copy.deepcopy(source[2].state_dict()))
        bellman.data.online.loads(tmp_path / "data")
    torch.manual_seed(3)
    want = _general_update(*general)
    torch.manual_seed(3)
    got = step()
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)
    for g, w in zip(_state(plain[0]), _state(general[0])):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5 * w.abs().max().item())


@needs_kernel
def test_it_draws_as_many_random_numbers_as_the_general_update():
    """The generator ends where the general update leaves it, so a run's later draws (the collector's
    exploration, the next batches) do not depend on which path trained it."""
    general, plain = _parts(), _parts()
    step = PlainUpdate(*plain)
    torch.manual_seed(5)
    _general_update(*general)
    after_general = torch.get_rng_state()
    torch.manual_seed(5)
    step()
    assert torch.equal(torch.get_rng_state(), after_general)


@needs_kernel
def test_it_applies_only_where_it_is_the_general_update():
    """Prioritized replay, distributional and noisy critics, PAL, several gradient steps per Bellman update
    and oneDNN's scoring (``precision.fused=false``), or the reference backend, take the general path."""
    assert PlainUpdate.applies(*_parts(), gpb=1)
    torch.manual_seed(0)
    bare = QTOptLoss(MLPCritic(OBS, ACT, [64]), -torch.ones(ACT), torch.ones(ACT), backend=FAST)  # (not wrapped)
    assert PlainUpdate.applies(bare, ClippedAdam(bare.parameters(), lr=1e-3, fused=True), PolyakLagUpdate(bare, tau=0.1, lag=2),
                               _parts()[3], gpb=1)
    assert not PlainUpdate.applies(*_parts(), gpb=2)
    assert PlainUpdate.applies(*_parts(twin=True, target_noise=0.2), gpb=1)
    assert not PlainUpdate.applies(*_parts(n_step=3), gpb=1)  # (per-transition discounts)
    assert not PlainUpdate.applies(*_parts(per=PERConfig()), gpb=1)
    assert not PlainUpdate.applies(*_parts("pal"), gpb=1)
    assert not PlainUpdate.applies(*_parts(critic=MLPCritic(OBS, ACT, [64], noisy_sigma=0.05)), gpb=1)
    assert not PlainUpdate.applies(*_parts(critic=QRCritic(OBS, ACT, [64]), loss_cls=QuantileQTOptLoss), gpb=1)
    assert not PlainUpdate.applies(*_parts(backend=Backend.choose("auto", "cpu", fused=False)), gpb=1)
    assert not PlainUpdate.applies(*_parts(backend=None), gpb=1)  # (the reference: precision="auto", no backend)


CRITICS = {  # the critics the plain update takes: the first-layer MLP and DDPG's (the action at a later layer)
    "mlp": lambda: MLPCritic(OBS, ACT, [64, 48]),
    "late": lambda: LateActionCritic(OBS, ACT, [64, 48], action_layer=1),
    "late, two trunk layers": lambda: LateActionCritic(OBS, ACT, [64, 56, 48], action_layer=2),
}


def _searched_parts(kind, backend=FAST, critic="mlp", **loss_kwargs):
    """``_parts`` with the target's search of ``kind`` (``memory`` or ``proposal``: the lean recipes'), built from
    seed 1, over the critic ``CRITICS[critic]``."""
    torch.manual_seed(1)
    loss_kwargs["critic"] = CRITICS[critic]()
    if kind == "memory":
        search = MemorySearch(SearchConfig(kind="memory"), ACT)
    else:
        search = ProposalSearch(SearchConfig(kind="proposal", proposal_hidden=[32, 16]), ACT, OBS)
    return _parts(search=search, backend=backend, **loss_kwargs)


@pytest.mark.parametrize("critic", sorted(CRITICS))
@pytest.mark.parametrize("kind", ["memory", "proposal"])
@pytest.mark.parametrize("stabilizers", [None, "smoothing", "twin"])
def test_the_plain_update_with_a_search_is_the_general_update(kind, stabilizers, critic):
    """With a memory or proposal search as the target's argmax (``search.kind=memory`` / ``proposal``) the plain
    update runs on any fast backend, the fused kernel or not: the search over the backend's scorer of theta1, as
    ``QTOptLoss.target_action`` runs it. From the same state and seed it leaves theta, theta1, theta2 (the twin's),
    the search's memory and its proposal where the general update does, to fp32 rounding (the backward written
    out; on the AVX2 path bit for bit), and the generator where the general update leaves it; over the first-layer
    MLP critic and DDPG's, whose trunk over the state it backpropagates into as well."""
    kwargs = {} if stabilizers is None else dict(**STABILIZED[stabilizers])
    general, plain = _searched_parts(kind, critic=critic, **kwargs), _searched_parts(kind, critic=critic, **kwargs)
    assert PlainUpdate.applies(*plain, gpb=1)
    step = PlainUpdate(plain[0], plain[1], plain[2], plain[3])
    for update in range(3):
        torch.manual_seed(100 + update)
        want = _general_update(*general)
        after_general = torch.get_rng_state()
        torch.manual_seed(100 + update)
        got = step()
        assert torch.equal(torch.get_rng_state(), after_general)
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)
        for g, w in zip(_state(plain[0]), _state(general[0])):
            torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5 * w.abs().max().item())
    searched, reference = plain[0].search, general[0].search
    for g, w in zip(searched.memory, reference.memory):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5, equal_nan=True)
    assert searched.memory[0].isfinite().any(-1).sum() > 0  # (it remembered the batches' slots)
    if kind == "proposal":
        for g, w in zip(searched.proposal.parameters(), reference.proposal.parameters()):
            torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6)


def test_a_searched_target_takes_the_plain_update_only_on_a_fast_backend():
    """A search's update on plain tensors needs a fast backend (its scorer); the reference's, prioritized replay or
    several gradient steps per Bellman update take the general path."""
    for kind in ("memory", "proposal"):
        assert PlainUpdate.applies(*_searched_parts(kind), gpb=1)
        assert PlainUpdate.applies(*_searched_parts(kind, backend=Backend.choose("fp32", "cpu")), gpb=1)
        assert not PlainUpdate.applies(*_searched_parts(kind, backend=None), gpb=1)
        assert not PlainUpdate.applies(*_searched_parts(kind, per=PERConfig()), gpb=1)
        assert not PlainUpdate.applies(*_searched_parts(kind), gpb=2)
        assert not PlainUpdate.applies(*_searched_parts(kind, loss_function="pal"), gpb=1)
