"""Bellman-update throughput on Ray (1 and 2 updater actors) against the single-process path, one run.

At paper settings (batch 256, CEM 64/6/2, 256x256 critic, Reacher sizes), every process on 1 torch
thread:

1. single process: ``BellmanUpdater.update()`` over local TorchRL buffers (sample, CEM targets, extend);
2. ``distributed.bellman_updaters`` = 1 and 2: ``BellmanWorker`` actors over the buffer actors, each
   with ``distributed.bellman_inflight`` (2) updates queued, the driver publishing the loss weights
   after every completed update (``target_sync_interval=1``, the default: one per gradient step);
3. the per-stage overheads (median round trips from the driver): weight publish and pull, data-buffer
   sample and length, training-buffer extend and sample, priority update; and the throughput for N
   updaters they project.

Usage: python benchmarks/bench_distributed.py [--seconds S] [--capacity N] [--num-cpus C]
The last line is ``bellman_updates_per_s_1=<x> ratio_2_vs_1=<y> ratio_1_vs_single=<z>``.
"""
from __future__ import annotations

import argparse
import collections
import logging
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("RL_WARNINGS", "False")  # the bare loss modules here have no target updater, by design

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_update import BATCH, CEM, HIDDEN, random_transitions  # noqa: E402
from qtopt_torchrl.bellman import BellmanUpdater  # noqa: E402
from qtopt_torchrl.data import PERConfig, make_data_buffer, make_training_buffer  # noqa: E402
from qtopt_torchrl.envs import env_dims, make_env  # noqa: E402
from qtopt_torchrl.fast import Backend  # noqa: E402
from qtopt_torchrl.modules import make_critic  # noqa: E402
from qtopt_torchrl.objectives import make_loss  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
logging.getLogger("torchrl").setLevel(logging.WARNING)  # it logs every actor it kills at INFO


def compose(num_cpus: float):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return hydra_compose(config_name="config", overrides=[
            f"batch_size={BATCH}", f"agent.hidden_sizes=[{','.join(map(str, HIDDEN))}]",
            f"cem.num_samples={CEM.num_samples}", f"cem.num_elites={CEM.num_elites}",
            f"cem.num_iterations={CEM.num_iterations}", "distributed=ray", "distributed.threads=1",
            f"distributed.bellman_resources.num_cpus={num_cpus}",
        ])


def fill(buffer, capacity: int, dims) -> None:
    for _ in range(capacity // 10_000):
        buffer.extend(random_transitions(10_000, *dims))


def single_process(cfg, spec, dims, capacity: int, seconds: float) -> tuple[float, float]:
    """Bellman updates/s of the single-process path, and the seconds of one target computation."""
    loss = make_loss(cfg, make_critic(cfg.agent, *dims, cfg.exploration), spec, CEM, cfg.precision.cem,
                     backend=Backend.from_config(cfg.precision, "cpu"))
    data = make_data_buffer(capacity, BATCH)
    fill(data, capacity, dims)
    bellman = BellmanUpdater(loss, data, make_training_buffer(BATCH, BATCH), BATCH)
    for _ in range(3):
        bellman.update()
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        bellman.update()
        count += 1
    ups = count / (time.perf_counter() - start)
    batch = data.sample(BATCH)
    compute = []
    for _ in range(10):
        t = time.perf_counter()
        loss.compute_target(batch)
        compute.append(time.perf_counter() - t)
    return ups, statistics.median(compute)


def distributed(ray, cfg, spec, dims, data, training, store, loss_weights, n: int, seconds: float) -> float:
    """Bellman updates/s of ``n`` updater actors, publishing the weights after every update."""
    from omegaconf import OmegaConf

    from qtopt_torchrl.distributed.actors import BellmanWorker

    plain = ray.put(OmegaConf.to_container(cfg, resolve=True))
    remote = ray.remote(BellmanWorker).options(num_cpus=float(cfg.distributed.bellman_resources.num_cpus))
    workers = [remote.remote(plain, i, dims, spec, [data.client(), None], training.client(), False, store)
               for i in range(n)]
    try:
        for _ in range(2):  # start-up and first pulls
            ray.get([w.update.remote() for w in workers])
        queued = collections.deque()
        for _ in range(int(cfg.distributed.bellman_inflight)):
            for w in workers:
                queued.append((w.update.remote(), w))
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            ref, worker = queued.popleft()
            ray.get(ref)
            count += 1
            store.publish.remote("loss", loss_weights)
            queued.append((worker.update.remote(), worker))
        ups = count / (time.perf_counter() - start)
        ray.get([ref for ref, _ in queued])
        return ups
    finally:
        for w in workers:
            ray.kill(w, no_restart=True)


def median_seconds(fn, reps: int = 30) -> float:
    fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="timed seconds per measurement")
    parser.add_argument("--capacity", type=int, default=50_000, help="data-buffer transitions")
    parser.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray instance")
    args = parser.parse_args()
    torch.set_num_threads(1)
    import ray

    from qtopt_torchrl.distributed.actors import WeightStore
    from qtopt_torchrl.distributed.buffers import make_ray_buffer

    env = make_env("ReacherBulletEnv-v0", seed=0, max_episode_steps=150)
    dims, spec = env_dims(env), env.action_spec
    cfg = compose(num_cpus=min(1.0, args.num_cpus / 2))
    print(f"threads=1 per process, batch {BATCH}, CEM {CEM.num_samples}/{CEM.num_elites}/{CEM.num_iterations}, "
          f"critic {HIDDEN}, Reacher {dims}, data buffer {args.capacity}, {args.seconds:g} s per measurement, "
          f"{os.cpu_count()} cores (load average {os.getloadavg()[0]:.2f} at start)")

    single, compute = single_process(cfg, spec, dims, args.capacity, args.seconds)
    print(f"single process:       {single:7.2f} Bellman updates/s (target computation alone {compute * 1e3:.1f} ms)")

    ray.init(address="local", num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
    try:
        data = make_ray_buffer(args.capacity, BATCH, None, False, {"num_cpus": 0})
        fill(data, args.capacity, dims)
        training = make_ray_buffer(BATCH, BATCH, None, True, {"num_cpus": 0})
        per_data = make_ray_buffer(args.capacity, BATCH, PERConfig(), False, {"num_cpus": 0})
        fill(per_data, args.capacity, dims)
        store = ray.remote(WeightStore).options(num_cpus=0).remote()
        loss = make_loss(cfg, make_critic(cfg.agent, *dims, cfg.exploration), spec, CEM, cfg.precision.cem,
                         backend=Backend.from_config(cfg.precision, "cpu"))
        weights = {k: v.detach().clone() for k, v in loss.state_dict().items()}
        ray.get(store.publish.remote("loss", weights))
        rates = {}
        for n in (1, 2):
            rates[n] = distributed(ray, cfg, spec, dims, data, training, store, weights, n, args.seconds)
            print(f"ray, {n} updater actor{'s' if n > 1 else ' '}: {rates[n]:7.2f} Bellman updates/s "
                  f"({rates[n] / single:.2f}x single process)")

        # Per-stage overheads: median driver round trips.
        batch = data.sample(BATCH)
        batch.set("target_value", torch.zeros(BATCH))
        index, priority = per_data.sample(BATCH)["index"], torch.rand(BATCH)
        stages = {
            "weight publish (driver -> store)": lambda: ray.get(store.publish.remote("loss", weights)),
            "weight pull (store -> worker)": lambda: ray.get(store.pull.remote("loss", -1)),
            "data buffer sample(256)": lambda: data.sample(BATCH),
            "data buffer len()": lambda: len(data),
            "training buffer extend(256)": lambda: training.extend(batch),
            "training buffer sample(256)": lambda: training.sample(),
            "priority update(256), PER buffer": lambda: per_data.update_priority(index, priority),
        }
        cost = {name: median_seconds(fn) for name, fn in stages.items()}
        megabytes = sum(v.numel() * v.element_size() for v in weights.values()) / 2**20
        print(f"per-stage overheads (median of 30 driver round trips; loss weights {megabytes:.2f} MB):")
        for name, seconds in cost.items():
            print(f"  {name:36s} {seconds * 1e3:7.2f} ms")
        # One remote update = its target computation + its round trips (pull, len, sample, extend).
        trips = (cost["weight pull (store -> worker)"] + cost["data buffer len()"]
                 + cost["data buffer sample(256)"] + cost["training buffer extend(256)"])
        per_updater = 1.0 / (compute + trips)
        buffer_bound = 1.0 / max(cost["data buffer len()"] + cost["data buffer sample(256)"],
                                 cost["training buffer extend(256)"])
        print(f"projection: one updater with its own core {per_updater:.2f} updates/s "
              f"(compute {compute * 1e3:.1f} ms + round trips {trips * 1e3:.1f} ms); buffer actors serve at most "
              f"{buffer_bound:.0f} updates/s")
        for n in (1, 2, 4, 8, 16, 32):
            projected = min(n * per_updater, buffer_bound)
            print(f"  N={n:2d} updaters: {projected:8.1f} updates/s ({projected / single:5.2f}x single process)")
        for buffer in (data, training, per_data):
            buffer.close()
    finally:
        ray.shutdown()
        env.close()
    print(f"bellman_updates_per_s_1={rates[1]:.3f} ratio_2_vs_1={rates[2] / rates[1]:.3f} "
          f"ratio_1_vs_single={rates[1] / single:.3f}")


if __name__ == "__main__":
    main()
