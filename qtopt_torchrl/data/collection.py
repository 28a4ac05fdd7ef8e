"""Collection, one path for both trainers: TorchRL's ``Collector`` over the training envs and the exploring policy.

Random actions while the warm-up frames last (the collector's ``init_random_frames``, counted in its frames), then
the CEM policy under ``ExplorationType.RANDOM``; the policy runs on ``device``, the envs and the batches on the CPU.
The single-process trainer takes one batched env step a batch (it counts ended episodes and trains after every
step); a Ray collector worker one training rollout a batch (an episode, or ``data.rollout_frames`` steps).

Between batches the collector carries the next step's tensordict (observations, step counts, episode returns) in
``Collector._carrier`` (torchrl 0.14), which its ``state_dict`` leaves out: ``collector_state`` saves it beside the
collector's counters and ``resume_collector`` puts it back, so that a resumed run continues its episodes exactly.
"""
from __future__ import annotations

import warnings
from collections.abc import Iterator

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType

COUNTERS = ("frames", "iter", "traj_pool")  # what of the collector's state_dict a checkpoint keeps (not its policy's)


def make_collector(env: EnvBase, policy: torch.nn.Module, device: torch.device, warmup_frames: int,
                   steps: int | None = 1, episode_cap: int = 1000) -> Collector:
    """TorchRL's collector of ``env`` acting with ``policy``, endless (``total_frames=-1``).

    Args:
        env: the training env (one, or a batched one), on the CPU.
        policy: the exploring policy (``modules.make_exploration_policy``), already on ``device``: the collector
            acts with this module itself, so that the weights the trainer steps are the ones it acts with.
        device: where the policy runs.
        warmup_frames: random frames the collector takes first (0: none).
        steps: env steps a batch: 1 (the single-process trainer's), ``data.rollout_frames`` (fixed-size
            rollouts); ``None``: one complete episode a batch, polled 50 steps at a time so that short episodes
            (early InvertedPendulum, Hopper) are yielded as soon as they end.
        episode_cap: the env's episode cap (``None`` steps: no more than this is polled at once).
    """
    per_batch = dict(frames_per_batch=steps * env.batch_size.numel()) if steps else dict(
        frames_per_batch=min(episode_cap, 50), trajs_per_batch=1, traj_format="cat")
    with warnings.catch_warnings():  # (the warm-up ends at the first batch at or past it, which is meant)
        warnings.filterwarnings("ignore", message="init_random_frames")
        collector = Collector(
            env, policy, total_frames=-1, init_random_frames=warmup_frames or None,
            exploration_type=ExplorationType.RANDOM, device=device, storing_device="cpu", env_device="cpu",
            # No preallocated batch (the collector would call the policy once to learn its outputs, drawing random
            # numbers before the run's first step): each batch is stacked anew, and so yielded without a copy.
            use_buffers=False, return_same_td=True,
            track_traj_ids=steps is None,  # (only assembling whole episodes reads the trajectory ids)
            auto_register_policy_transforms=False, **per_batch,
        )
    if collector.policy is not policy:  # (a copy would keep acting with the first weights)
        raise RuntimeError(f"the collector copied the policy to {device}: move all of it there first")
    return collector


def collector_state(collector: Collector) -> dict:
    """What continues ``collector`` exactly: its ``state_dict``'s counters (frames, the warm-up's measure;
    trajectory ids where it keeps them) and the carried tensordict that ``state_dict`` leaves out (``carrier``)."""
    state = collector.state_dict()
    return {**{key: state[key] for key in COUNTERS if key in state}, "carrier": collector._carrier}


def resume_collector(collector: Collector, state: dict | None, frames: int) -> None:
    """Continue ``collector`` from ``collector_state``'s ``state``, its envs already restored to where it was
    taken; ``None``: its new episodes go on. Without the collector's counters (``None``, or a checkpoint of the
    trainer that stepped its envs itself, whose ``carry`` is this carrier) its warm-up counts the run's ``frames``.
    """
    counters = {"frames": frames, "iter": -1, **{key: state[key] for key in COUNTERS if state and key in state}}
    collector.load_state_dict(counters, strict=False)  # (not the env's or the policy's state: the run's own)
    carrier = None if state is None else state["carrier"]
    if carrier is not None:  # (kept as the collector keeps it: without a device where policy and envs differ)
        collector._carrier = carrier.clear_device_() if collector._carrier_has_no_device else carrier.to(
            collector.env_device)


def collected_steps(collector: Collector) -> Iterator[TensorDictBase]:
    """The collector's one-step batches without their time dimension: ``[num_envs]`` transitions (``[]`` for one
    env), as the trainer takes them."""
    for batch in collector:
        yield batch[..., 0]

