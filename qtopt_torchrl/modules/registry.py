"""The critics by name (``agent.critic``): the one list that ``make_critic`` builds from and the config checks read.

A new critic is one class and one YAML file: the class, decorated with ``@register_critic("name")`` in a module
that ``qtopt_torchrl.modules`` imports, takes ``(observation_dim, action_dim, hidden_sizes, noisy_sigma=...)``
and, as keyword arguments, the agent keys it reads, named as in ``conf/agent/*.yaml`` (a key the agent file
does not set keeps the argument's default); ``conf/agent/<agent>.yaml`` sets ``critic: name`` and those keys.
Its constructor's checks are the config checks' (``config.validate`` builds it once at the config's sizes).
A distributional critic (``distributional = True``: ``quantiles``, QR or IQN style) trains with
``QuantileQTOptLoss``; a scalar one with ``QTOptLoss``.
"""
from __future__ import annotations

import inspect

from torch import nn

from qtopt_torchrl.modules.critic import IQNCritic, LateActionCritic, MLPCritic, QRCritic

CRITICS: dict[str, type[nn.Module]] = {}
_COMMON = ("self", "observation_dim", "action_dim", "hidden_sizes", "noisy_sigma")  # what make_critic passes itself


def register_critic(name: str):
    """Class decorator: ``agent.critic=name`` builds this class."""
    def register(cls: type[nn.Module]) -> type[nn.Module]:
        if CRITICS.get(name, cls) is not cls:
            raise ValueError(f"agent.critic={name!r} is registered twice: {CRITICS[name].__name__} and {cls.__name__}")
        CRITICS[name] = cls
        return cls

    return register


register_critic("mlp")(MLPCritic)  # QT-Opt's scalar Q(s, a)
register_critic("qr")(QRCritic)  # Q2R-Opt: QR-DQN's fixed quantiles
register_critic("iqn")(IQNCritic)  # Q2F-Opt: IQN's sampled fractions
register_critic("late_action")(LateActionCritic)  # DDPG's: the action enters a later layer, so candidates are cheap


def critic_class(name: str) -> type[nn.Module]:
    """The class of ``agent.critic=name``; a ``ValueError`` naming the registered ones otherwise."""
    if name not in CRITICS:
        raise ValueError(f"agent.critic={name!r} is not one of {', '.join(CRITICS)}")
    return CRITICS[name]


def agent_arguments(cls: type[nn.Module], agent_cfg) -> dict:
    """The keyword arguments of ``cls`` that ``agent_cfg`` sets (its constructor's parameters, by name)."""
    parameters = inspect.signature(cls.__init__).parameters
    return {name: agent_cfg[name] for name in parameters if name not in _COMMON and name in agent_cfg}


def build_critic(agent_cfg, observation_dim: int, action_dim: int, noisy_sigma: float | None = None,
                 cls: type[nn.Module] | None = None) -> nn.Module:
    """The network of ``agent_cfg`` (a config group or a dict; ``cls``, default ``critic_class(agent_cfg["critic"])``)."""
    cls = cls or critic_class(agent_cfg["critic"])
    return cls(observation_dim, action_dim, list(agent_cfg["hidden_sizes"]), noisy_sigma=noisy_sigma,
               **agent_arguments(cls, agent_cfg))
