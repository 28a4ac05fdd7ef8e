"""The Ray actors of distributed QT-Opt: weight store, collectors and Bellman updaters.

They are plain classes (``ray.remote`` is applied by the trainer, with the resources and restart
policy of ``conf/distributed/ray.yaml``), built from the same ``make_*`` builders as the single-process
trainer, so one can also be unit-tested in-process.

- ``WeightStore`` holds the latest published weights under a name (``policy``, ``loss``) with a
  version. Workers *pull*: each task starts by asking for anything newer than what they hold. A
  worker that Ray restarted holds version -1 and so gets the latest weights on its first task.
- ``CollectorWorker`` runs one env with TorchRL's ``Collector`` (``data.collection.make_collector``, the
  single-process trainer's, one rollout a batch) and writes each rollout's transitions into the data buffer
  actor itself; the driver receives only the frame count and the finished episodes' returns.
- ``BellmanWorker`` runs the single-process ``BellmanUpdater`` over buffer-actor clients: sample the
  data buffer(s), CEM targets over the lagged critics, extend the training buffer.

Every task returns the worker's ``incarnation`` (a random id drawn in ``__init__``): when it changes,
Ray restarted the actor, and the driver counts a restart.
"""
from __future__ import annotations

import uuid

import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase

from qtopt_torchrl.bellman import BellmanUpdater, keep_data_weights
from qtopt_torchrl.data import select_transitions
from qtopt_torchrl.data.collection import make_collector
from qtopt_torchrl.data.mixing import MixedReplay
from qtopt_torchrl.envs import check_env_id, make_env
from qtopt_torchrl.fast import Backend
from qtopt_torchrl.modules import CEMConfig, make_actor, make_critic, make_exploration_policy
from qtopt_torchrl.objectives import make_loss


class WeightStore:
    """The latest published weights per name, with a version that grows by one per publication."""

    def __init__(self):
        self.weights: dict[str, tuple[int, dict]] = {}

    def publish(self, name: str, weights: dict) -> int:
        version = self.weights.get(name, (-1, None))[0] + 1
        self.weights[name] = (version, weights)
        return version

    def pull(self, name: str, have_version: int) -> tuple[int, dict] | None:
        """``(version, weights)`` if newer than ``have_version``, else ``None`` (nothing is sent)."""
        entry = self.weights.get(name)
        if entry is None or entry[0] <= have_version:
            return None
        return entry


def _pull(store, name: str, module: torch.nn.Module, have_version: int) -> int:
    import ray

    newer = ray.get(store.pull.remote(name, have_version))
    if newer is None:
        return have_version
    version, weights = newer
    module.load_state_dict(weights)
    return version


def _worker_setup(cfg, seed: int) -> None:
    from qtopt_torchrl.allocator import keep_freed_memory
    from qtopt_torchrl.trainer import seed_everything

    torch.set_num_threads(int(cfg.distributed.threads))
    keep_freed_memory()
    seed_everything(seed)


class CollectorWorker:
    """One env and one TorchRL ``Collector`` acting with the latest published policy.

    Args:
        cfg: the run's config (a plain container; it crosses process boundaries).
        index: the collector's number (its env seed is ``seed + 1000 * (index + 1)``).
        data_buffer: a client of the online data buffer actor.
        store: the ``WeightStore`` actor.
    """

    def __init__(self, cfg: dict, index: int, data_buffer, store):
        self.cfg = OmegaConf.create(cfg)
        self.incarnation = uuid.uuid4().hex
        seed = int(self.cfg.seed) + 1000 * (index + 1)
        _worker_setup(self.cfg, seed)
        self.episode_cap = self.cfg.env.max_episode_steps or check_env_id(self.cfg.env.id).max_episode_steps or 1000
        self.env = make_env(self.cfg.env.id, seed=seed, max_episode_steps=self.episode_cap)
        critic = make_critic(self.cfg.agent, *_dims(self.env), self.cfg.exploration)
        backend = Backend.from_config(self.cfg.precision, torch.device("cpu"))  # (the fast code, chosen once)
        actor = make_actor(critic, self.env.action_spec, CEMConfig(**self.cfg.cem), self.cfg.precision.cem,
                           backend=backend)
        self.policy = make_exploration_policy(actor, self.env.action_spec, self.cfg.exploration)
        self.data_buffer, self.store = data_buffer, store
        self.version = -1
        self.rollouts = None

    def _iterator(self, warmup_left: int):
        """The collector's rollouts: an episode each, or ``data.rollout_frames`` steps."""
        self.collector = make_collector(self.env, self.policy, torch.device("cpu"), warmup_left,
                                        steps=self.cfg.data.rollout_frames or None, episode_cap=self.episode_cap)
        return iter(self.collector)

    def collect(self, warmup_left: int) -> dict:
        """One rollout into the data buffer; returns its frames, finished-episode returns, incarnation.

        Args:
            warmup_left: this collector's share of the random warm-up frames still to collect (read
                when its TorchRL collector is first built, i.e. after a restart too).
        """
        self.version = _pull(self.store, "policy", self.policy, self.version)
        if self.rollouts is None:
            self.rollouts = self._iterator(warmup_left)
        rollout = next(self.rollouts)
        done = rollout["next", "done"].reshape(-1)
        returns = rollout["next", "episode_reward"].reshape(-1)[done].tolist()
        self.data_buffer.extend(select_transitions(rollout))
        return {"frames": rollout.numel(), "returns": returns, "incarnation": self.incarnation,
                "policy_version": self.version,
                "reward_max": float(rollout["next", "reward"].abs().max())}  # (the driver's divergence bound)

    def shutdown(self) -> None:
        if self.rollouts is not None:
            self.collector.shutdown()
        self.env.close()


def _dims(env) -> tuple[int, int]:
    from qtopt_torchrl.envs import env_dims

    return env_dims(env)


class RemoteBellmanUpdater(BellmanUpdater):
    """``BellmanUpdater`` over buffer-actor clients, which ``is_prioritized`` cannot inspect: whether the
    training buffer is prioritized is passed in (then the data-buffer importance weights travel as
    ``data_priority_weight``)."""

    def __init__(self, loss, data, training_buffer, batch_size: int, training_prioritized: bool, device):
        super().__init__(loss, data, training_buffer, batch_size)
        self.training_prioritized = training_prioritized
        self.device = device

    def sample(self) -> TensorDictBase:
        keys = self.loss.tensor_keys
        return keep_data_weights(self.data.sample(self.batch_size, keys).to(self.device), self.training_prioritized, keys)


class BellmanWorker:
    """A Bellman updater: pulls the target critics, samples the data buffer(s), pushes targets.

    Args:
        cfg: the run's config (a plain container).
        index: the updater's number (seeds its sampling and CEM).
        dims: ``(observation_dim, action_dim)``.
        action_spec: the env's action spec (the CEM's box).
        data_buffers: clients of the online and offline data buffer actors (``None`` for an absent one).
        training_buffer: a client of the training buffer actor.
        training_prioritized: whether the training buffer is prioritized.
        store: the ``WeightStore`` actor.
    """

    def __init__(self, cfg: dict, index: int, dims, action_spec, data_buffers, training_buffer,
                 training_prioritized: bool, store):
        self.cfg = OmegaConf.create(cfg)
        self.incarnation = uuid.uuid4().hex
        _worker_setup(self.cfg, int(self.cfg.seed) + 2000 * (index + 1))
        cem = CEMConfig(**self.cfg.cem)
        critic = make_critic(self.cfg.agent, *dims, self.cfg.exploration)
        gpu = float(self.cfg.distributed.bellman_resources.num_gpus) > 0
        device = torch.device("cuda" if gpu else "cpu")
        backend = Backend.from_config(self.cfg.precision, device)  # (the fast code, chosen once)
        self.loss = make_loss(self.cfg, critic, action_spec, cem, self.cfg.precision.cem, backend=backend).to(device)
        online, offline = data_buffers
        self.updater = RemoteBellmanUpdater(
            self.loss, MixedReplay(online, offline), training_buffer, int(self.cfg.batch_size),
            training_prioritized, device,
        )
        self.store = store
        self.version = -1

    def update(self, online_fraction: float = 1.0) -> dict:
        """One Bellman update with the latest targets; returns the weights' version and incarnation."""
        self.version = _pull(self.store, "loss", self.loss, self.version)
        if self.updater.data.offline is not None:
            self.updater.data.online_fraction = online_fraction
        self.updater.update()
        return {"incarnation": self.incarnation, "target_version": self.version}
