"""Distributed QT-Opt on a local Ray instance (2 CPUs): a run through run.py, priority routing to the
right buffer actor, a Bellman updater killed mid-run, and resuming across modes."""
import collections
import importlib.util
import shutil
from types import SimpleNamespace

import pytest
import torch

ray = pytest.importorskip("ray")

from tensordict import TensorDict  # noqa: E402

from test_end_to_end import ROOT, TINY, _rows  # noqa: E402
from test_end_to_end import _run as run_tiny  # noqa: E402

from qtopt_torchrl.config import validate  # noqa: E402
from qtopt_torchrl.data import PERConfig  # noqa: E402
from qtopt_torchrl.errors import ConfigError  # noqa: E402

# Two collectors and two Bellman updaters share the 2 CPUs of CI's local Ray instance.
RAY = [
    "distributed=ray", "distributed.num_cpus=2", "distributed.collector_resources.num_cpus=0.5",
    "distributed.bellman_resources.num_cpus=0.5",
    "data.rollout_frames=null",  # (a collector's task is one episode: the update counts below are per episode)
]
# The failure tests resume that run with one collector and one Bellman updater: the run's schedule is per
# episode, so its counts are the same, and each actor process costs ~5 s of CPU to start (torch, TorchRL).
# With one updater, the killed one is the only one: the run can go on only through its restart.
ONE_EACH = ["distributed.collectors=1", "distributed.bellman_updaters=1"]


def _run(run_dir, *overrides):
    """The single-process tests' tiny run, without the final evaluation."""
    return run_tiny(run_dir, "eval.final_episodes=0", *overrides)


def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture(scope="module")
def distributed_run(tmp_path_factory):
    """One tiny distributed run through run.py (its own local Ray instance): 4 Reacher episodes."""
    run_dir = tmp_path_factory.mktemp("distributed") / "run"
    proc = _run(run_dir, "total_frames=600", "replay=per", *RAY)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir


@pytest.fixture(scope="module")
def local_ray():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.mark.slow
def test_distributed_run_through_run_py_writes_eval_csv_and_a_checkpoint_single_process_resumes(
    distributed_run, tmp_path
):
    rows = _rows(distributed_run)
    assert [int(r["frames"]) for r in rows] == [0, 300, 600]
    # The single-process schedule: training starts once the 300 warm-up frames (150 per collector) are
    # in, then 8 updates per rollout: rollouts 2, 3 and 4.
    assert int(rows[-1]["updates"]) == 3 * 8
    assert all(float(r["episode_length"]) == 150 for r in rows)
    state = torch.load(distributed_run / "checkpoint" / "state.pt", weights_only=False)
    assert state["counters"]["frames"] == 600 and state["counters"]["updates"] == 24
    assert (distributed_run / "checkpoint" / "data_buffer").is_dir()

    copy = tmp_path / "run"
    shutil.copytree(distributed_run, copy)
    proc = _run(copy, "total_frames=750", "replay=per", "resume=true", "distributed=none", "data.rollout_frames=null")
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = _rows(copy)
    assert [int(r["frames"]) for r in rows] == [0, 300, 600, 750]
    assert int(rows[-1]["updates"]) == 24 + 8


@pytest.mark.slow
def test_killing_a_bellman_updater_mid_run_does_not_stop_a_resumed_distributed_run(
    distributed_run, tmp_path, local_ray
):
    from qtopt_torchrl.distributed.trainer import DistributedTrainer

    copy = tmp_path / "run"
    shutil.copytree(distributed_run, copy)
    cfg = _compose(*TINY, *RAY, *ONE_EACH, "replay=per", "total_frames=900", "resume=true",
                   "logging.tensorboard=false", "eval.final_episodes=0")
    trainer = DistributedTrainer(cfg, copy)
    original, calls = trainer._bellman_update, []

    def bellman_update_with_a_kill():
        calls.append(1)
        if len(calls) == 2:  # SIGKILL of the actor process; Ray restarts it (max_restarts=-1)
            ray.kill(trainer._workers["bellman_updaters"][0], no_restart=False)
        original()

    trainer._bellman_update = bellman_update_with_a_kill
    trainer.train()
    assert trainer.restarts["bellman_updaters"] >= 1
    rows = _rows(copy)
    assert [int(r["frames"]) for r in rows] == [0, 300, 600, 900]
    assert int(rows[-1]["updates"]) == 24 + 2 * 8  # no update lost to the dead actor
    assert ray.is_initialized()  # a Ray the trainer did not start is left running


@pytest.mark.slow
def test_a_dead_buffer_actor_stops_the_run_with_its_name_and_the_checkpoint_intact(
    distributed_run, tmp_path, local_ray
):
    """Buffers are not restarted (their transitions die with them): the run stops with a line naming the
    buffer, not as a Bellman updater that "kept failing", and the last checkpoint is left as it was."""
    from qtopt_torchrl.distributed.trainer import DistributedTrainer
    from qtopt_torchrl.errors import RunStopped

    copy = tmp_path / "run"
    shutil.copytree(distributed_run, copy)
    checkpoint = {p: p.read_bytes() for p in sorted((copy / "checkpoint").rglob("*")) if p.is_file()}
    cfg = _compose(*TINY, *RAY, *ONE_EACH, "replay=per", "total_frames=900", "resume=true",
                   "logging.tensorboard=false", "eval.final_episodes=0", "checkpoint.interval_frames=100000",
                   "checkpoint.interval_minutes=null")
    trainer = DistributedTrainer(cfg, copy)
    original, calls = trainer._bellman_update, []

    def bellman_update_with_a_dead_buffer():
        calls.append(1)
        if len(calls) == 2:
            ray.kill(trainer.training_buffer._rb, no_restart=True)
        original()

    trainer._bellman_update = bellman_update_with_a_dead_buffer
    with pytest.raises(RunStopped, match=r"^the training buffer actor died .* continue from it with resume=true"):
        trainer.train()
    assert trainer.restarts["bellman_updaters"] == 0
    assert {p: p.read_bytes() for p in sorted((copy / "checkpoint").rglob("*")) if p.is_file()} == checkpoint


def test_priorities_reach_the_source_buffer_actor(local_ray):
    from qtopt_torchrl.data import route_priorities
    from qtopt_torchrl.distributed.buffers import make_ray_buffer

    per = PERConfig(alpha=1.0)
    online, offline = (make_ray_buffer(64, 16, per, False, {"num_cpus": 0}) for _ in range(2))
    training = make_ray_buffer(16, 16, None, True, {"num_cpus": 0})
    try:
        for buffer in (online, offline):
            buffer.extend(TensorDict({"observation": torch.randn(64, 3)}, [64]))
        # A trained batch: samples 0-1 came from the online buffer (index 3), 2-3 from the offline one (index 5).
        batch = TensorDict(
            {
                "td_error": torch.tensor([1e6, 1e6, 1e6, 1e6]),
                "data_source": torch.tensor([0, 0, 1, 1]),
                "data_index": torch.tensor([3, 3, 5, 5]),
                "index": torch.arange(4),
            },
            [4],
        )
        route_priorities(batch, [online, offline], training)  # what the distributed trainer calls
        # Priority 1e6 against 63 others at 1: each buffer now samples its own prioritized index.
        assert (online.sample(256)["index"] == 3).float().mean() > 0.99
        assert (offline.sample(256)["index"] == 5).float().mean() > 0.99
    finally:
        for buffer in (online, offline, training):
            buffer.close()


def test_missing_ray_stops_with_one_line_naming_the_install(monkeypatch):
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else find_spec(name, *a))
    from qtopt_torchrl.cli import trainer_class

    validate(_compose("distributed=ray"))  # (the config checks import nothing of Ray's)
    with pytest.raises(ConfigError) as err:
        trainer_class(_compose("distributed=ray"))
    assert str(err.value) == 'distributed=ray needs Ray, an optional extra: pip install -e ".[distributed]"'


@pytest.mark.parametrize(
    "override, key",
    [
        ("distributed.bellman_updaters=0", "distributed.bellman_updaters"),
        ("distributed.collector_resources.num_cpus=-1", "distributed.collector_resources.num_cpus"),
        ("distributed.max_restarts=-2", "distributed.max_restarts"),
        ("data.save_dataset=true", "data.save_dataset"),
    ],
)
def test_bad_distributed_values_name_the_key(override, key):
    with pytest.raises(ConfigError) as err:
        validate(_compose("distributed=ray", override))
    assert key in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("cpus, share", [(2.0, 0.5), (3.0, 0.75), (16.0, 1.0)])
def test_default_resources_fit_the_machine(monkeypatch, cpus, share):
    """The README's command (2 collectors, 2 Bellman updaters) on a 2-core machine: each reserves half a
    CPU, so all four are placed (with 1 CPU each they would need 4 and stay pending)."""
    from qtopt_torchrl.distributed import trainer as dtrainer

    monkeypatch.setattr(dtrainer.ray, "cluster_resources", lambda: {"CPU": cpus})
    cfg = _compose("distributed=ray", "distributed.collectors=2", "distributed.bellman_updaters=2")
    validate(cfg)
    dtrainer.check_resources(cfg)  # raises if they do not fit
    assert cfg.distributed.collector_resources.num_cpus == share == cfg.distributed.bellman_resources.num_cpus
    # a fixed reservation leaves the rest to the "auto" ones
    cfg = _compose("distributed=ray", "distributed.bellman_resources.num_cpus=0.5", "distributed.collectors=2")
    dtrainer.fit_worker_cpus(cfg)
    assert cfg.distributed.collector_resources.num_cpus == min(1.0, (cpus - 1) / 2)


def _fake_clock(monkeypatch, module) -> list[float]:
    """``time.monotonic`` and ``time.sleep`` on a clock that moves only when slept on (or set)."""
    clock = [0.0]
    monkeypatch.setattr(module.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(module.time, "sleep", lambda s: clock.__setitem__(0, clock[0] + max(s, 0.0)))
    return clock


def _bare_trainer(module):
    """A ``DistributedTrainer`` with only its failure bookkeeping: no Ray, no workers, no buffers."""
    trainer = module.DistributedTrainer.__new__(module.DistributedTrainer)
    trainer.dist = SimpleNamespace(bellman_inflight=1)  # (the limits are WorkerHealth's)
    trainer.health = module.WorkerHealth(max_restarts=-1)
    trainer._check_buffers = lambda: None
    trainer._count_restart = lambda *args, **kwargs: None
    trainer._incarnations = {kind: {} for kind in module.KINDS}
    trainer._dead = {}
    trainer._bellman_inflight = collections.deque()
    trainer._start_workers = trainer._stop_workers = trainer._maybe_publish = lambda: None
    return trainer


def test_a_restarting_bellman_updater_is_waited_for_with_backoff_and_given_up_on_after_the_patience(monkeypatch):
    """The only Bellman updater, restarting for a while (its start-up imports torch and TorchRL), fails every
    task sent to it: the driver backs off (0.5 s, doubling, at most RETRY_MAX_S) instead of resubmitting at
    once, and gives up only after RESTART_PATIENCE_S without a finished task. (The driver once resubmitted at
    once and stopped the run after 100 failed tasks, which one updater restarting on a busy machine reached
    in well under a second.)"""
    from ray.exceptions import ActorUnavailableError

    from qtopt_torchrl.distributed import health
    from qtopt_torchrl.distributed import trainer as module
    from qtopt_torchrl.errors import RunStopped

    clock = _fake_clock(monkeypatch, module)
    submitted, back_at = [], [60.0]

    class Updater:  # its tasks fail until the clock reaches back_at
        class update:  # noqa: N801 - (an actor method's .remote)
            @staticmethod
            def remote(online_fraction):
                submitted.append(clock[0])
                return "a task"

    def get(ref):
        if clock[0] < back_at[0]:
            raise ActorUnavailableError("restarting", None)
        return {"incarnation": "the second"}

    monkeypatch.setattr(module, "ray", SimpleNamespace(get=get))
    trainer = _bare_trainer(module)
    trainer._workers = {"collectors": [], "bellman_updaters": [Updater()]}
    trainer.data = SimpleNamespace(online_fraction=1.0)
    trainer._bellman_update()  # returns with the first update of the restarted updater
    waits = [b - a for a, b in zip(submitted, submitted[1:])]
    assert waits[:4] == [0.5, 1.0, 2.0, 4.0] and max(waits) == health.RETRY_MAX_S, waits
    assert 60 <= submitted[-1] < 60 + health.RETRY_MAX_S and len(submitted) < 20  # (the old driver: 101 tasks in 0 s)
    assert trainer.health.failures("bellman_updaters", 0) == 0  # it answered: the count starts again
    back_at[0] = float("inf")  # it never comes back
    with pytest.raises(RunStopped, match=r"^bellman_updater 0 kept failing \(ActorUnavailableError\) for 30\d s"):
        trainer._bellman_update()
    assert clock[0] - 60 > health.RESTART_PATIENCE_S


def test_a_collector_backing_off_after_failures_does_not_hold_up_the_others(monkeypatch):
    """Collector 0, restarting, fails every task; collector 1 finishes an episode a second. Its rollouts reach the
    trainer at that rate while collector 0 backs off: the driver waits for whichever comes first, a result or the
    end of a backoff. (It once slept through each backoff, up to RETRY_MAX_S, holding collector 1's rollouts back:
    30 of them took 146 s.)"""
    from ray.exceptions import ActorUnavailableError

    from qtopt_torchrl.distributed import trainer as module

    clock = _fake_clock(monkeypatch, module)
    resubmitted = collections.Counter()

    class Task:  # one collect task, done at ``ready``: collector 0's fail after 0.1 s, collector 1's succeed after 1 s
        def __init__(self, slot):
            self.slot, self.ready = slot, clock[0] + (0.1 if slot == 0 else 1.0)
            resubmitted[slot] += 1

    def wait(refs, num_returns=1, timeout=None):  # ray.wait on the fake clock
        first = min(task.ready for task in refs)
        if timeout is not None and first > clock[0] + timeout:
            clock[0] += timeout
            return [], list(refs)
        clock[0] = max(clock[0], first)
        done = [task for task in refs if task.ready <= clock[0]][:num_returns]
        return done, [task for task in refs if task not in done]

    def get(task):
        if task.slot == 0:
            raise ActorUnavailableError("restarting", None)
        return {"incarnation": "the first", "frames": 150, "returns": []}

    monkeypatch.setattr(module, "ray", SimpleNamespace(wait=wait, get=get))
    trainer = _bare_trainer(module)
    trainer.cfg = SimpleNamespace(data=SimpleNamespace(mode="online"))
    trainer._workers = {"collectors": [None, None], "bellman_updaters": []}
    trainer._submit_collect = Task
    rollouts = trainer._rollouts()
    for _ in range(30):
        next(rollouts)
    assert 30 <= clock[0] < 31, f"30 of collector 1's rollouts took {clock[0]:.1f} s"
    # Collector 0 kept failing, backing off to RETRY_MAX_S: 0.5 + 1 + 2 + 4 s, then one task every 5 s.
    assert trainer.health.failures("collectors", 0) == resubmitted[0] and 8 <= resubmitted[0] <= 10
