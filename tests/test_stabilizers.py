"""Issue 20's candidates (``stabilizers``): n-step returns, target smoothing, the twin critic, LayerNorm; each off by
default, each off the fast path."""
import functools

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from qtopt_torchrl.config import validate
from qtopt_torchrl.data.nstep import n_step_rollout
from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.modules import CEMConfig, MLPCritic, make_critic, network_of
from qtopt_torchrl.modules.layernorm import LayerNormCritic
from qtopt_torchrl.objectives import QTOptLoss, Stabilizers
from qtopt_torchrl.fast.plain import relu_mlp
from qtopt_torchrl.fast.update import PlainUpdate
from test_config import _compose
from test_plain_update import ACT, OBS, _parts, _transitions, needs_kernel


def _rollout(rewards, terminated, done, obs_dim=1):
    """A rollout ``[*, T]`` whose next observation at step t is ``t + 1`` (plus 100 per row)."""
    rewards = torch.as_tensor(rewards, dtype=torch.float32)
    shape = rewards.shape
    t = torch.arange(shape[-1], dtype=torch.float32).expand(shape).clone()
    if rewards.dim() > 1:
        t += 100 * torch.arange(shape[0], dtype=torch.float32).unsqueeze(-1)
    return TensorDict({
        "observation": t.unsqueeze(-1).expand(*shape, obs_dim).clone(),
        "action": torch.zeros(*shape, 1),
        "next": {
            "observation": (t + 1).unsqueeze(-1).expand(*shape, obs_dim).clone(),
            "reward": rewards.unsqueeze(-1),
            "terminated": torch.as_tensor(terminated).reshape(*shape, 1),
            "done": torch.as_tensor(done).reshape(*shape, 1),
        },
    }, list(shape))


def test_n_step_returns_by_hand():
    # steps 0-2: an episode that terminates at step 2; steps 3-4: one the rollout cuts (not done)
    rollout = _rollout([1.0, 2.0, 3.0, 4.0, 5.0], [False, False, True, False, False], [False, False, True, False, False])
    before = rollout.clone()
    out = n_step_rollout(rollout, 3, 0.5)
    assert out["next", "reward"].flatten().tolist() == [1 + 1 + 0.75, 2 + 1.5, 3.0, 4 + 2.5, 5.0]
    assert out["next", "observation"].flatten().tolist() == [3.0, 3.0, 3.0, 5.0, 5.0]
    assert out["next", "terminated"].flatten().tolist() == [True, True, True, False, False]
    assert out["discount"].flatten().tolist() == [0.125, 0.25, 0.5, 0.25, 0.5]
    assert (rollout == before).all()  # the rollout (its single-step returns and flags) is left as it was
    assert n_step_rollout(rollout, 1, 0.5)["next", "reward"].flatten().tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]


def test_n_step_windows_stop_at_truncation_and_stay_in_their_env():
    # two envs [2, 4]: env 0 truncates at step 1; windows never run from one env's row into the other's
    rollout = _rollout([[1.0, 1.0, 1.0, 1.0], [2.0, 2.0, 2.0, 2.0]],
                       [[False] * 4, [False] * 4], [[False, True, False, False], [False] * 4])
    out = n_step_rollout(rollout, 2, 0.9)
    assert out["next", "reward"][0].flatten().tolist() == pytest.approx([1.9, 1.0, 1.9, 1.0])
    assert out["next", "reward"][1].flatten().tolist() == pytest.approx([3.8, 3.8, 3.8, 2.0])
    assert out["discount"][0].flatten().tolist() == pytest.approx([0.81, 0.9, 0.81, 0.9])
    assert out["next", "observation"][0].flatten().tolist() == [2.0, 2.0, 4.0, 4.0]  # truncated: bootstraps
    assert out["next", "observation"][1].flatten().tolist() == [102.0, 103.0, 104.0, 104.0]
    assert not out["next", "terminated"].any()


def _loss(**kwargs):
    torch.manual_seed(0)
    critic = make_critic(OmegaConf.create({"critic": "mlp", "hidden_sizes": [32, 32]}), OBS, ACT)
    return QTOptLoss(critic, -torch.ones(ACT), torch.ones(ACT), cem=CEMConfig(), gamma=0.9,
                               precision="fp32", **kwargs)


def _batch(n=16):
    return _transitions(n, seed=3)


def test_off_it_is_qtopts_target(monkeypatch):
    # all off: r + gamma (1 - terminated) min(Q_theta1, Q_theta2)(s', a*) at the search's a*, unsmoothed
    loss = _loss()
    batch = _batch()
    a_star = torch.tensor([[0.5, -0.5]])
    _known_action(loss, monkeypatch, a_star)
    target = loss.compute_target(batch)
    next_obs, reward = batch["next", "observation"], batch["next", "reward"].reshape(-1)
    action = a_star.expand(16, -1)
    q = torch.minimum(_q(loss, loss.target_value_network_params, next_obs, action),
                      _q(loss, loss.lagged_value_network_params, next_obs, action))
    not_done = 1 - batch["next", "terminated"].reshape(-1).float()
    torch.testing.assert_close(target, reward + 0.9 * not_done * q)


def _known_action(loss, monkeypatch, action):
    monkeypatch.setattr(loss, "target_action", lambda next_obs, tensordict=None: (action.expand(next_obs.shape[0], -1), None))


def _q(loss, params, obs, action):
    network = network_of(loss.value_network)
    with loss.params_in(params):
        return network(obs, action).squeeze(-1)


def test_target_smoothing_scores_a_noisy_clipped_action(monkeypatch):
    loss = _loss(target_noise=10.0, target_noise_clip=0.3)
    a = torch.tensor([[0.9, -0.2]]).expand(1000, -1)
    smoothed = loss.smooth(a)
    assert (smoothed <= 1).all() and (smoothed >= -1).all()
    assert ((smoothed - a).abs() <= 0.3 + 1e-6).all()  # clipped at 0.3 half-widths (the box's half-width is 1)
    assert (smoothed[:, 0] == 1.0).float().mean() > 0.4 and (smoothed - a).abs().max() > 0.09  # noisy, box-clipped
    batch = _batch()
    a_star = torch.tensor([[0.5, -0.5]])
    _known_action(loss, monkeypatch, a_star)
    torch.manual_seed(2)
    target = loss.compute_target(batch)
    torch.manual_seed(2)
    action = loss.smooth(a_star.expand(16, -1))
    next_obs, reward = batch["next", "observation"], batch["next", "reward"].reshape(-1)
    q = torch.minimum(_q(loss, loss.target_value_network_params, next_obs, action),
                      _q(loss, loss.lagged_value_network_params, next_obs, action))
    not_done = 1 - batch["next", "terminated"].reshape(-1).float()
    assert torch.allclose(target, reward + 0.9 * not_done * q)
    loss.target_noise = 0.0
    assert not torch.allclose(loss.compute_target(batch), target)  # the noise changed the target


def test_the_twin_is_independent_and_its_target_replaces_the_lagged_copy(monkeypatch):
    loss = _loss(twin=True)
    first = loss.value_network_params.flatten_keys()
    twin = loss.twin_value_network_params.flatten_keys()
    assert all(not torch.equal(first[k], twin[k]) for k in first.keys() if k.endswith("weight"))
    batch = _batch()
    a_star = torch.tensor([[0.1, 0.7]])
    _known_action(loss, monkeypatch, a_star)
    next_obs, reward = batch["next", "observation"], batch["next", "reward"].reshape(-1)
    action = a_star.expand(16, -1)
    q1 = _q(loss, loss.target_value_network_params, next_obs, action)
    q2 = loss.twin_q(next_obs, action, loss.target_twin_value_network_params)
    assert not torch.allclose(q1, q2)
    not_done = 1 - batch["next", "terminated"].reshape(-1).float()
    assert torch.allclose(loss.compute_target(batch), reward + 0.9 * not_done * torch.minimum(q1, q2))
    # both critics regress to that target: the loss has gradients in the twin's parameters too
    out = loss(batch)
    out["loss_value"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.twin_value_network_params.values(True, True))


def test_a_stored_discount_replaces_gamma(monkeypatch):
    loss = _loss()
    _known_action(loss, monkeypatch, torch.tensor([[0.0, 0.0]]))
    batch = _batch()
    one_step = loss.compute_target(batch)
    batch.set("discount", torch.full((16, 1), 0.9**3))
    three_step = loss.compute_target(batch)
    reward = batch["next", "reward"].reshape(-1)
    assert torch.allclose((three_step - reward), (one_step - reward) * 0.9**2, atol=1e-6)


def test_layer_norm_critic_scores_as_it_evaluates():
    torch.manual_seed(0)
    critic = network_of(make_critic(OmegaConf.create({"critic": "mlp", "hidden_sizes": [32, 16]}), OBS, ACT,
                                    layer_norm=True))
    assert isinstance(critic, LayerNormCritic) and not relu_mlp(critic)
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in critic.modules()) == 2
    obs, actions = torch.randn(5, OBS), torch.rand(5, 7, ACT) * 2 - 1
    expected = critic(obs.unsqueeze(1).expand(-1, 7, -1).reshape(-1, OBS), actions.reshape(-1, ACT)).reshape(5, 7)
    assert torch.allclose(critic.scorer(obs)(actions), expected, atol=1e-5)
    assert torch.allclose(critic.scorer(obs, torch.bfloat16)(actions), expected, atol=0.05)
    # normalised: the first hidden layer's pre-activations have mean 0 and std 1 over units at initialisation
    pre = critic.torso[0](critic.embed_state(obs) + critic.action_layer(actions[:, 0]))
    assert torch.allclose(pre.mean(-1), torch.zeros(5), atol=1e-5)


@needs_kernel
def test_smoothing_and_the_twin_run_on_the_fast_path_n_step_and_layer_norm_do_not():
    # (tests/test_plain_update.py: the fast path's smoothing and twin are the general path's, step for step)
    assert PlainUpdate.applies(*_parts(), gpb=1)
    for options in ({"target_noise": 0.2}, {"twin": True}, {"twin": True, "target_noise": 0.2}, {}):
        loss_cls = functools.partial(QTOptLoss, **options)
        assert PlainUpdate.applies(*_parts(loss_cls=loss_cls), gpb=1), options
    loss_cls = functools.partial(QTOptLoss, twin=True, n_step=3)  # (per-transition discounts)
    assert not PlainUpdate.applies(*_parts(loss_cls=loss_cls), gpb=1)
    assert not PlainUpdate.applies(*_parts(critic=LayerNormCritic(OBS, ACT, [64, 48])), gpb=1)


def test_settings_off_in_the_paper_recipe_and_bad_values_are_one_line_errors():
    cfg = _compose("recipe=paper")
    assert Stabilizers.of(cfg) == Stabilizers() and not Stabilizers.of(cfg).in_loss
    assert Stabilizers.of(_compose()) == Stabilizers(target_noise=0.2)  # the default (recipe=tuned) smooths its target
    assert Stabilizers.of(OmegaConf.create({})) == Stabilizers()  # configs that predate the block
    assert Stabilizers.of(_compose("stabilizers.n_step=3")).in_loss
    for override, message in (("stabilizers.n_step=0", "stabilizers.n_step=0 must be an integer >= 1"),
                              ("stabilizers.twin=3", "stabilizers.twin=3 must be true or false"),
                              ("stabilizers.target_noise=-1", "stabilizers.target_noise=-1"),
                              ("+stabilizers.nstep=3", "stabilizers.nstep is not a setting")):
        with pytest.raises(ConfigError, match=message.replace("+", r"\+")):
            validate(_compose(override))
    with pytest.raises(ConfigError, match="for the scalar critic"):
        from qtopt_torchrl.trainer import Trainer
        Trainer(_compose("agent=q2r_opt", "stabilizers.twin=true", "threads=1"), "/tmp/unused-stabilizers")


def test_the_trainer_stores_n_step_transitions(tmp_path):
    from qtopt_torchrl.trainer import Trainer

    cfg = _compose("stabilizers.n_step=3", "collector.num_envs=1", "batch_size=32", "agent.hidden_sizes=[16]",
                   "threads=1", "logging.tensorboard=false", "replay.capacity=1000")
    trainer = Trainer(cfg, tmp_path)
    rollout = trainer.env.rollout(20, break_when_any_done=False)
    for t in range(20):  # the trainer's collection: one env step at a time
        trainer._ingest(rollout[t], 150)
    stored = trainer.data.online.storage[: len(trainer.data.online)]
    expected = n_step_rollout(rollout, 3, cfg.gamma)
    assert len(stored) == 18  # the last two steps' windows are still open
    assert torch.allclose(stored["next", "reward"].reshape(-1), expected["next", "reward"].reshape(-1)[:18])
    assert torch.equal(stored["next", "observation"], expected["next", "observation"][:18])
    assert torch.allclose(stored["discount"].reshape(-1), torch.full((18,), cfg.gamma**3))
    assert not isinstance(trainer.update, PlainUpdate)  # (the general path runs the n-step loss)
    trainer.eval_env.close()


def test_target_smoothing_noise_is_in_half_widths_of_a_box_that_is_not_symmetric():
    # TD3's noise std 0.2 and clip 0.5 are in half-widths of the box: on [-2, 0.5] (half-width 1.25) the noise on
    # an action at the centre has std 0.2 x 1.25 (clipped at 0.5 x 1.25), not 0.2.
    low, high = torch.tensor([-2.0, -2.0]), torch.tensor([0.5, 0.5])
    loss = QTOptLoss(MLPCritic(3, 2, [8]), low, high, target_noise=0.2, target_noise_clip=0.5)
    torch.manual_seed(0)
    centre = ((low + high) / 2).expand(40_000, 2)
    noise = loss.smooth(centre) - centre
    # a N(0, 0.2) clipped to +-0.5 has std 0.1978 (in half-widths)
    torch.testing.assert_close(noise.std(0), torch.full((2,), 0.1978 * 1.25), atol=0.004, rtol=0)
    assert noise.abs().max() <= 0.5 * 1.25 + 1e-6 and noise.mean(0).abs().max() < 0.005
