"""A new critic or element loss is one registered part (and its YAML file): the config checks, ``make_critic`` and
the losses take it from the registries, with nothing else to edit."""
import pytest
import torch
from omegaconf import OmegaConf

from qtopt_torchrl.config import validate
from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.modules import MLPCritic, make_critic, network_of, register_critic
from qtopt_torchrl.modules.registry import CRITICS
from qtopt_torchrl.objectives import QTOptLoss, QuantileQTOptLoss
from qtopt_torchrl.objectives.elements import ELEMENT_LOSSES, register_element_loss

from test_config import _compose


class ScaledCritic(MLPCritic):
    """A toy critic with one agent key of its own."""

    def __init__(self, observation_dim, action_dim, hidden_sizes=(256, 256), noisy_sigma=None, scale: float = 1.0):
        if scale <= 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        super().__init__(observation_dim, action_dim, hidden_sizes, noisy_sigma=noisy_sigma)
        self.scale = scale


@pytest.fixture
def scaled_critic():
    register_critic("scaled")(ScaledCritic)
    yield
    del CRITICS["scaled"]


@pytest.fixture
def l1_loss():
    register_element_loss("l1", element=lambda d, kappa, alpha: d.abs())
    yield
    del ELEMENT_LOSSES["l1"]


def test_the_registries_hold_this_projects_parts():
    assert list(CRITICS) == ["mlp", "qr", "iqn", "late_action"] and list(ELEMENT_LOSSES) == ["huber", "mse", "pal"]
    assert [name for name, form in ELEMENT_LOSSES.items() if form.quantile is None] == ["mse"]
    assert [name for name, form in ELEMENT_LOSSES.items() if form.corrects_sampling] == ["pal"]


def test_a_registered_critic_is_an_agent_critic_option(scaled_critic):
    cfg = _compose("agent.critic=scaled", "+agent.scale=2.5")
    validate(cfg)
    critic = network_of(make_critic(cfg.agent, 5, 2))
    assert type(critic) is ScaledCritic and critic.scale == 2.5 and critic.head.in_features == 256
    # its constructor's checks are the config checks', one line naming the key
    with pytest.raises(ConfigError, match=r"^agent.scale=-1.0: scale must be > 0, got -1.0 \(agent=qtopt\)$"):
        validate(_compose("agent.critic=scaled", "+agent.scale=-1.0"))


def test_an_unregistered_critic_is_refused():
    with pytest.raises(ConfigError, match=r"agent.critic='scaled' is not one of mlp, qr, iqn"):
        validate(_compose("agent.critic=scaled"))


def test_a_registered_element_loss_is_a_loss_option(l1_loss):
    validate(_compose("loss.name=l1"))
    validate(_compose("loss.name=l1", "replay=per"))  # (it does not correct for prioritization itself)
    with pytest.raises(ConfigError, match="loss=l1 has no quantile form for agent=q2r_opt"):
        validate(_compose("agent=q2r_opt", "loss.name=l1"))
    loss = QTOptLoss(MLPCritic(1, 1, [4]), -torch.ones(1), torch.ones(1), loss_function="l1")
    delta = torch.tensor([-2.0, 0.5, 1.0])
    assert torch.equal(loss.element_loss(delta), delta.abs())
    with pytest.raises(ValueError, match="no quantile form"):
        from qtopt_torchrl.modules import QRCritic

        QuantileQTOptLoss(QRCritic(1, 1, [4], num_quantiles=3), -torch.ones(1), torch.ones(1), loss_function="l1")


def test_every_agent_and_loss_file_names_a_registered_part():
    from test_config import CONF

    for path in sorted((CONF / "agent").glob("*.yaml")):
        assert OmegaConf.load(path).critic in CRITICS, path.name
    for path in sorted((CONF / "loss").glob("*.yaml")):
        assert OmegaConf.load(path).name in ELEMENT_LOSSES, path.name
