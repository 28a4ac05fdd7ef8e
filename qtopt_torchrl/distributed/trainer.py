"""The trainer of distributed QT-Opt: the single-process ``Trainer`` with its stages on Ray actors.

    collectors (N actors) --rollouts--> data buffer actor(s) <--priorities-- trainer (driver)
    Bellman updaters (M actors): sample data buffer(s), CEM targets -> training buffer actor
    trainer: sample training buffer -> gradient step -> targets -> publish weights to the WeightStore

The driver runs ``Trainer.train`` unchanged: its loop, evaluation, logging, ``eval.csv`` and
checkpoints, and builds the same replay (``data.replay.make_replay``), its buffers Ray actors (``_buffers``).
This subclass replaces what the loop's hooks do: ``_rollouts`` yields the summaries of
rollouts that collectors already wrote into the data buffer, ``_ingest`` counts their frames and
one training rollout each (a collector's task is one episode, or ``data.rollout_frames``),
``_bellman_update`` waits for one Bellman batch from the updaters' pipeline, ``_set_beta`` sets the
annealed beta inside the buffer actors. Priorities go back through the single-process ``route_priorities``:
the buffers it is handed are TorchRL ``RayReplayBuffer`` owners, whose ``update_priority`` is a call
to the buffer actor each sample came from. The schedule is the single-process one (``schedule.Schedule``:
``training.updates_per_rollout`` gradient steps per ended rollout, evaluations, checkpoints, beta and the
online fraction by frames), so curves compare.

Weights flow one way, through the ``WeightStore`` actor: the trainer publishes the policy every
``distributed.policy_sync_interval`` gradient steps and the loss (online, Polyak and lagged critics)
every ``distributed.target_sync_interval``; workers pull what is newer at the start of each task.
"""
from __future__ import annotations

import collections
import logging
import math
import time

import ray
import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from ray.exceptions import ActorUnavailableError, RayActorError

from qtopt_torchrl.config import validate
from qtopt_torchrl.data import is_prioritized
from qtopt_torchrl.distributed.actors import BellmanWorker, CollectorWorker, WeightStore
from qtopt_torchrl.distributed.buffers import RayBuffers, driver_node_strategy
from qtopt_torchrl.distributed.health import WorkerHealth
from qtopt_torchrl.envs import env_dims
from qtopt_torchrl.errors import ConfigError, RunStopped
from qtopt_torchrl.trainer import Trainer

log = logging.getLogger(__name__)
WORKER_ERRORS = (RayActorError, ActorUnavailableError)
KINDS = ("collectors", "bellman_updaters")


def start_ray(dist: DictConfig) -> bool:
    """Start a local Ray instance (``distributed.address`` empty) or join a cluster; returns whether
    this process started Ray (and so shuts it down). A Ray already initialised here is reused."""
    if ray.is_initialized():
        return False
    options = dict(include_dashboard=False, log_to_driver=bool(dist.worker_logs), logging_level=logging.WARNING)
    if dist.address:
        ray.init(address=str(dist.address), **options)
    else:
        ray.init(address="local", num_cpus=dist.num_cpus, **options)
    return True


def fit_worker_cpus(cfg: DictConfig) -> None:
    """Resolve ``num_cpus: auto`` of the collectors and Bellman updaters: the Ray cluster's CPUs (less the
    buffers') shared evenly among them, at most 1 each; 2 collectors and 2 updaters on a 2-core machine
    reserve 0.5 CPU each. The reservation only places the actors: each runs ``distributed.threads``
    torch threads whatever it reserves. The resolved numbers go into the run's ``config.yaml``."""
    dist = cfg.distributed
    auto = [g for g in ("collector_resources", "bellman_resources") if dist[g].num_cpus == "auto"]
    if not auto:
        return
    collectors = 0 if cfg.data.mode == "offline" else dist.collectors
    have = ray.cluster_resources().get("CPU", 0.0) - 3 * float(dist.buffer_resources.num_cpus)
    fixed = sum(n * float(dist[g].num_cpus) for g, n in (("collector_resources", collectors),
                                                          ("bellman_resources", dist.bellman_updaters)) if g not in auto)
    sharing = (collectors if "collector_resources" in auto else 0) + (dist.bellman_updaters if "bellman_resources" in auto else 0)
    share = min(1.0, math.floor(max(have - fixed, 0.0) / max(sharing, 1) * 100) / 100)
    with open_dict(cfg):
        for group in auto:
            dist[group].num_cpus = share if share > 0 else 0.01  # (too little: check_resources says so)


def check_resources(cfg: DictConfig) -> None:
    """The actors' CPUs must fit the cluster, or Ray would leave them pending forever."""
    dist = cfg.distributed
    fit_worker_cpus(cfg)
    collectors = 0 if cfg.data.mode == "offline" else dist.collectors
    need = collectors * float(dist.collector_resources.num_cpus) + dist.bellman_updaters * float(
        dist.bellman_resources.num_cpus
    ) + (3 * float(dist.buffer_resources.num_cpus))
    have = ray.cluster_resources().get("CPU", 0.0)
    if need > have:
        raise ConfigError(
            f"distributed: {collectors} collectors x {dist.collector_resources.num_cpus} CPU + "
            f"{dist.bellman_updaters} bellman_updaters x {dist.bellman_resources.num_cpus} CPU (+ buffers) = "
            f"{need:g} CPUs > the Ray cluster's {have:g}: lower distributed.collector_resources.num_cpus / "
            f"distributed.bellman_resources.num_cpus (fractions are fine) or the actor counts"
        )


class DistributedTrainer(Trainer):
    """``Trainer`` with collectors, buffers and Bellman updaters as Ray actors (``distributed=ray``).

    Args:
        cfg: the composed config, with ``distributed=ray``.
        run_dir: where ``eval.csv``, TensorBoard scalars, the config and checkpoints go (the driver's disk).
    """

    plain_updates = False  # (its data buffers live in Ray actors)
    collects_here = False  # (its collectors are Ray actors, with the same collector: CollectorWorker)

    def __init__(self, cfg: DictConfig, run_dir):
        validate(cfg)
        self.dist = cfg.distributed
        self._owns_ray = start_ray(self.dist)
        self._workers = {kind: [] for kind in KINDS}
        self.store = None
        self.training_buffer = None
        self.restarts = {kind: 0 for kind in KINDS}
        self._incarnations = {kind: {} for kind in KINDS}
        self.health = WorkerHealth(int(self.dist.max_restarts))  # failed tasks, backoffs
        self._bellman_inflight: collections.deque = collections.deque()
        self._published = {"policy": None, "loss": None}
        self._dead: dict[tuple[str, int], str | None] = {}  # (kind, slot) -> the incarnation that failed
        try:
            check_resources(cfg)
            super().__init__(cfg, run_dir)  # builds the buffer actors through _buffers
            self.bellman = None  # the updaters are actors
            # TorchRL's Ray owner objects pass isinstance checks for the class their actor holds, so
            # is_prioritized, and with it route_priorities, work on them as on local buffers.
            self._training_prioritized = is_prioritized(self.training_buffer)
            self._beta_clients = [
                b.client() for b in [*self.data.buffers, self.training_buffer] if b is not None and is_prioritized(b)
            ]
        except BaseException:
            self.close()
            raise

    def _buffers(self) -> RayBuffers:
        """The replay's buffers (``data.replay``) as Ray actors on the driver's node."""
        return RayBuffers(self.cfg.batch_size, OmegaConf.to_container(self.dist.buffer_resources, resolve=True))

    # ----------------------------------------------------------------------------- workers
    def _worker_options(self, kind: str) -> dict:
        resources = self.dist.collector_resources if kind == "collectors" else self.dist.bellman_resources
        return dict(
            **OmegaConf.to_container(resources, resolve=True),
            max_restarts=int(self.dist.max_restarts), max_task_retries=0,
        )

    def _start_workers(self) -> None:
        # Constructor arguments go to the object store once and the driver keeps their references:
        # Ray re-runs __init__ with them when it restarts a worker, so they must outlive the first one.
        cfg = ray.put(OmegaConf.to_container(self.cfg, resolve=True))
        self._constructor_args = [cfg]
        self.store = ray.remote(WeightStore).options(
            num_cpus=0, scheduling_strategy=driver_node_strategy(), max_restarts=0
        ).remote()
        self._publish("policy")
        self._publish("loss")
        if self.cfg.data.mode != "offline":
            remote = ray.remote(CollectorWorker).options(**self._worker_options("collectors"))
            online = ray.put(self.data.online.client())
            self._constructor_args.append(online)
            self._workers["collectors"] = [
                remote.remote(cfg, i, online, self.store) for i in range(self.dist.collectors)
            ]
        remote = ray.remote(BellmanWorker).options(**self._worker_options("bellman_updaters"))
        data = ray.put([b.client() if b is not None else None for b in self.data.buffers])
        dims = env_dims(self.env)
        spec, training = ray.put(self.env.action_spec), ray.put(self.training_buffer.client())
        self._constructor_args += [data, spec, training]
        self._workers["bellman_updaters"] = [
            remote.remote(cfg, i, dims, spec, data, training, self._training_prioritized, self.store)
            for i in range(self.dist.bellman_updaters)
        ]

    def _stop_workers(self) -> None:
        for kind in KINDS:
            for worker in self._workers[kind]:
                try:
                    ray.kill(worker, no_restart=True)
                except Exception:  # noqa: BLE001 - already gone
                    pass
            self._workers[kind] = []
        self._bellman_inflight.clear()

    def _publish(self, name: str) -> None:
        module = self.policy if name == "policy" else self.loss
        weights = {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}
        self.store.publish.remote(name, weights)  # ordered after earlier publications; not awaited
        self._published[name] = self.updates

    def _maybe_publish(self) -> None:
        for name, interval in (("policy", self.dist.policy_sync_interval), ("loss", self.dist.target_sync_interval)):
            if self.updates - self._published[name] >= interval:
                self._publish(name)

    def _note_result(self, kind: str, slot: int, incarnation: str) -> None:
        """A worker answered: a new incarnation not yet counted is a restart Ray did transparently;
        the incarnation a failure was counted against answering again was only unreachable."""
        self.health.answered(kind, slot)
        known = self._incarnations[kind].get(slot)
        self._incarnations[kind][slot] = incarnation
        if self._dead.get((kind, slot)) == incarnation:  # counted as dead, but it was not restarted
            self._count_restart(kind, -1)
        elif known is not None and known != incarnation and self._dead.get((kind, slot)) != known:
            self._count_restart(kind, +1, slot)
        self._dead.pop((kind, slot), None)

    def _note_failure(self, kind: str, slot: int, err: Exception) -> None:
        """A worker's task failed: it died (Ray restarts it) or is unreachable; its work is resubmitted after
        its backoff (``health``), elsewhere meanwhile where there is an elsewhere. A buffer actor's death
        fails the tasks of the workers that call it: it is named, not blamed on them."""
        self._check_buffers()
        self.health.failed(kind, slot, err)  # (raises RunStopped past the limits)
        if (kind, slot) not in self._dead:  # one count per incarnation, however many tasks it had
            self._dead[(kind, slot)] = self._incarnations[kind].get(slot)
            log.warning("%s %d died or is unreachable (%s); Ray restarts it and its work is resubmitted",
                        kind[:-1], slot, type(err).__name__)
            self._count_restart(kind, +1, slot)

    def _check_buffers(self) -> None:
        """Stop with one line if a buffer actor died: buffers are not restarted (their transitions went
        with the process), so the run continues only from its last checkpoint, which holds them."""
        for name, buffer in (("online data", self.data.online), ("offline data", self.data.offline),
                             ("training", self.training_buffer)):
            if buffer is None:
                continue
            try:
                len(buffer)  # a live actor answers at once
            except WORKER_ERRORS as err:
                raise RunStopped(
                    f"the {name} buffer actor died ({type(err).__name__}) at frame {self.frames}, update "
                    f"{self.updates}: its transitions are lost with it; the last checkpoint is untouched: continue "
                    f"from it with resume=true (distributed.worker_logs=true shows the actor's last words)"
                ) from None

    def _count_restart(self, kind: str, change: int, slot: int | None = None) -> None:
        self.restarts[kind] += change
        if change > 0:
            log.warning("%s restarts so far: %d", kind[:-1], self.restarts[kind])
        self._log({f"train/restarts_{kind}": self.restarts[kind]})

    # ----------------------------------------------------------------------------- hooks
    def _rollouts(self):
        """Summaries of rollouts the collectors wrote into the data buffer, first done first served."""
        self._start_workers()
        try:
            if self.cfg.data.mode == "offline":
                while True:
                    yield None
            slots = range(len(self._workers["collectors"]))
            inflight = {self._submit_collect(slot): slot for slot in slots}
            while True:
                # A slot without a task in flight is backing off after a failure: resubmitted when that ends.
                now = time.monotonic()
                backing_off = [s for s in slots if s not in inflight.values()]
                for slot in [s for s in backing_off if self.health.ready_at("collectors", s) <= now]:
                    backing_off.remove(slot)
                    inflight[self._submit_collect(slot)] = slot
                next_ready = min((self.health.ready_at("collectors", s) for s in backing_off), default=None)
                if not inflight:  # every collector is backing off
                    time.sleep(next_ready - now)
                    continue
                # The first result, or the end of the first backoff: the others' rollouts are not held up.
                done, _ = ray.wait(list(inflight), num_returns=1,
                                   timeout=None if next_ready is None else max(next_ready - now, 0.0))
                if not done:
                    continue
                slot = inflight.pop(done[0])
                try:
                    result = ray.get(done[0])
                except WORKER_ERRORS as err:
                    self._note_failure("collectors", slot, err)
                    continue
                self._note_result("collectors", slot, result["incarnation"])
                inflight[self._submit_collect(slot)] = slot  # collects while the driver trains
                yield result
        finally:
            self._stop_workers()

    def _submit_collect(self, slot: int):
        n = len(self._workers["collectors"])
        warmup_left = math.ceil(max(0, self.cfg.data.warmup_frames - self.frames) / n)
        return self._workers["collectors"][slot].collect.remote(warmup_left)

    def _ingest(self, rollout, offline_frames: int) -> tuple[int, int]:
        """Count a collector's rollout (already in the data buffer actor): its frames and one rollout."""
        frames = offline_frames if rollout is None else rollout["frames"]
        self.frames += frames
        self.train_episodes += 1
        if rollout is not None:
            self.train_returns.extend(rollout["returns"])
            self.reward_max = max(self.reward_max, rollout.get("reward_max", 0.0))  # (the divergence bound)
            for value in rollout["returns"]:
                self._log({"train/episode_return": value})
        return frames, 1

    def _set_beta(self, beta: float) -> None:
        for client in self._beta_clients:  # the sampler lives in the actor: set it there
            client.set_beta(beta)

    def _bellman_update(self) -> None:
        """Wait for the oldest queued Bellman update, keeping every updater's queue full (the batch
        reaches the training-buffer actor, and is sampled from there)."""
        self._maybe_publish()
        workers = self._workers["bellman_updaters"]
        while True:
            depth = len(workers) * int(self.dist.bellman_inflight)
            while len(self._bellman_inflight) < depth:
                now = time.monotonic()
                slot = min(
                    range(len(workers)),
                    key=lambda s: (self.health.ready_at("bellman_updaters", s) > now,
                                   sum(1 for _, q in self._bellman_inflight if q == s)),
                )
                # Only when every updater is backing off: the driver has nothing else to wait for.
                delay = self.health.ready_at("bellman_updaters", slot) - now
                if delay > 0:
                    time.sleep(delay)
                ref = workers[slot].update.remote(self.data.online_fraction)
                self._bellman_inflight.append((ref, slot))
            ref, slot = self._bellman_inflight.popleft()
            try:
                result = ray.get(ref)
            except WORKER_ERRORS as err:
                self._note_failure("bellman_updaters", slot, err)
                continue
            self._note_result("bellman_updaters", slot, result["incarnation"])
            return

    # ----------------------------------------------------------------------------- lifetime
    def train(self):
        try:
            return super().train()
        except WORKER_ERRORS:  # the driver's own calls (sampling the training buffer) reach a dead buffer
            self._check_buffers()
            raise
        finally:
            if any(self.restarts.values()):
                log.warning("restarts: %s", ", ".join(f"{k}={v}" for k, v in self.restarts.items()))
            self.close()

    def close(self) -> None:
        """Stop the workers, the buffer actors and (if this process started it) Ray."""
        self._stop_workers()
        data = getattr(self, "data", None)
        for buffer in [*(data.buffers if data is not None else []), self.training_buffer]:
            if buffer is not None and getattr(buffer, "is_alive", False):
                buffer.close()
        if self.store is not None:
            ray.kill(self.store, no_restart=True)
            self.store = None
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
            self._owns_ray = False
