"""Every combination of replay, loss and exploration with agent=qtopt runs end to end (tiny budget)."""
import csv
import itertools
import math

import pytest
from hydra import compose, initialize_config_dir

import torch
from torchrl.modules import NoisyLinear

from qtopt_torchrl.data import is_prioritized
from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.modules.critic import network_of
from qtopt_torchrl.modules.noisy import FactorisedNoisyLinear
from qtopt_torchrl.objectives.functional import huber_element, mse_element, pal_element
from qtopt_torchrl.trainer import Trainer

from test_end_to_end import ROOT, TINY

REPLAYS = ["replay=uniform", "replay=per replay.prioritize=data", "replay=per replay.prioritize=training",
           "replay=per replay.prioritize=both"]
LOSSES = ["loss=huber", "loss=mse", "loss=pal"]
EXPLORATIONS = ["exploration=epsilon", "exploration=noisy"]


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.parametrize(
    "replay, loss, exploration",
    [c for c in itertools.product(REPLAYS, LOSSES, EXPLORATIONS) if not ("per" in c[0] and c[1] == "loss=pal")],
)
def test_combination_runs_and_does_what_it_names(tmp_path, replay, loss, exploration):
    overrides = [*TINY, "total_frames=450", "logging.tensorboard=false", *replay.split(), loss, exploration]
    trainer = Trainer(_compose(*overrides), tmp_path)
    trainer.train()
    with open(tmp_path / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["frames"]) == 450 and int(rows[-1]["updates"]) == 2 * 8
    assert all(math.isfinite(float(r["return_mean"])) for r in rows)
    _check_replay(trainer, replay)
    _check_loss(trainer, loss.split("=")[1])
    _check_exploration(trainer, exploration.split("=")[1])


def _weights_vary(buffer) -> bool:
    """Whether the buffer's priorities were written back: its importance weights are not all equal."""
    return float(buffer.sample(256)["priority_weight"].std()) > 1e-4


def _check_replay(trainer, replay):
    where = "none" if replay == "replay=uniform" else replay.split("prioritize=")[1]
    data, training, batch = trainer.data.online, trainer.training_buffer, trainer.cfg.batch_size
    assert is_prioritized(data) == (where in ("data", "both"))
    assert is_prioritized(training) == (where in ("training", "both"))
    if where in ("data", "both"):
        assert _weights_vary(data)  # the loss's priorities reached the data buffer: sampling changed
    if where in ("training", "both"):
        assert training.storage.max_size == 4 * batch and _weights_vary(training)
    else:
        assert training.storage.max_size == batch  # the paper's one-batch training buffer


def _check_loss(trainer, name):
    delta = torch.tensor([-3.0, -0.5, 0.2, 2.5])  # both sides of kappa = 1, where the three differ
    expected = {"huber": huber_element(delta, 1.0), "mse": mse_element(delta),
                "pal": pal_element(delta, float(trainer.cfg.loss.get("alpha", 0.4)), 1.0)}[name]
    assert torch.allclose(trainer.loss.element_loss(delta), expected)


def _check_exploration(trainer, name):
    head = network_of(trainer.loss.value_network).head
    if name == "noisy":
        assert isinstance(head, FactorisedNoisyLinear)
        init = trainer.cfg.exploration.sigma_init / head.in_features**0.5
        sigma = trainer.loss.value_network_params["module", "head", "weight_sigma"]
        assert not torch.allclose(sigma, torch.full_like(sigma, init))  # trained through the noise
    else:
        assert not isinstance(head, NoisyLinear)


def test_pal_with_per_is_refused_with_one_line():
    with pytest.raises(ConfigError, match="corrects for prioritization twice") as err:
        Trainer(_compose(*TINY, "replay=per", "loss=pal"), "/tmp/unused")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("agent", ["q2r_opt", "q2f_opt"])
@pytest.mark.parametrize(
    "extensions",
    ["replay=uniform loss=huber exploration=epsilon", "replay=per loss=huber exploration=noisy",
     "replay=per replay.prioritize=both loss=huber exploration=epsilon", "replay=uniform loss=pal exploration=noisy"],
)
def test_distributional_agents_run_with_the_extensions(tmp_path, agent, extensions):
    overrides = [*TINY, "total_frames=450", "logging.tensorboard=false", f"agent={agent}", *extensions.split(),
                 "agent.hidden_sizes=[32,32]"]
    if agent == "q2r_opt":
        overrides.append("agent.num_quantiles=16")
    else:
        overrides += ["agent.num_taus=8", "agent.num_target_taus=8", "agent.num_scoring_taus=4"]
    Trainer(_compose(*overrides), tmp_path).train()
    with open(tmp_path / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["updates"]) == 16 and all(math.isfinite(float(r["return_mean"])) for r in rows)


def test_gaussian_exploration_adds_noise_of_sigma_half_widths_clipped_to_the_box():
    """exploration=gaussian: the collector's actions are the CEM's plus N(0, sigma x half-width) per dimension,
    inside the box; evaluation (DETERMINISTIC) acts with the CEM alone."""
    from omegaconf import OmegaConf
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule
    from torchrl.data import Bounded
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from qtopt_torchrl.modules import make_exploration_policy

    spec = Bounded(low=torch.tensor([-1.0, -4.0]), high=torch.tensor([1.0, 4.0]), shape=(2,))
    greedy = torch.tensor([0.0, 3.9])  # the second dimension next to its upper bound
    actor = TensorDictModule(lambda obs: greedy.expand(obs.shape[0], 2), in_keys=["observation"], out_keys=["action"])
    cfg = OmegaConf.create({"name": "gaussian", "sigma": 0.1})
    policy = make_exploration_policy(actor, spec, cfg)
    torch.manual_seed(0)
    td = TensorDict({"observation": torch.zeros(20000, 3)}, [20000])
    with set_exploration_type(ExplorationType.RANDOM):
        actions = policy(td.clone())["action"]
    assert float(actions[:, 0].std()) == pytest.approx(0.1 * 1.0, rel=0.03)  # half-width 1
    assert float(actions[:, 0].mean()) == pytest.approx(0.0, abs=0.005)
    assert float(actions[:, 1].max()) <= 4.0 and float((actions[:, 1] == 4.0).float().mean()) == pytest.approx(
        0.4, abs=0.03)  # half-width 4: std 0.4, so P(3.9 + noise > 4) = P(z > 0.25) = 0.40, projected onto the bound
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(policy(td.clone())["action"], greedy.expand(20000, 2))


def test_a_gaussian_exploring_run_trains(tmp_path):
    cfg = _compose(*TINY, "total_frames=450", "logging.tensorboard=false", "exploration=gaussian",
                   "exploration.sigma=0.2")
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    assert any(type(m).__name__ == "AdditiveGaussianModule" for m in trainer.policy.modules())
    with open(tmp_path / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["updates"]) == 2 * 8 and all(math.isfinite(float(r["return_mean"])) for r in rows)


def test_qtopt_with_the_late_action_critic_trains_with_the_extensions(tmp_path):
    """``agent=qtopt_late_action`` (DDPG's critic: the action enters the second layer) through the whole loop, with
    PER and noisy nets: its scorer, its losses and its noisy head are the general code's."""
    overrides = [*TINY, "total_frames=450", "logging.tensorboard=false", "agent=qtopt_late_action",
                 "agent.hidden_sizes=[32,32]", "replay=per", "exploration=noisy"]
    Trainer(_compose(*overrides), tmp_path).train()
    with open(tmp_path / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["updates"]) == 16 and all(math.isfinite(float(r["return_mean"])) for r in rows)
