"""The QT-Opt training loop, read top to bottom like the paper's Fig. 1.

    step the envs with the CEM policy (all of them at once) -> data buffer
    for every training rollout that just ended, updates_per_rollout gradient steps:
        Bellman updater: sample data buffer, CEM over lagged targets -> training buffer
        gpb times: sample training buffer -> loss -> gradient step -> target update
    every eval.interval_frames: evaluate; every checkpoint.interval_frames: checkpoint

The x-axis is environment frames. A training rollout is one episode of one env (a time limit ends
one too): the paper's "one rollout per 32 training steps", whatever ``collector.num_envs`` is and
however long episodes are; with ``data.rollout_frames`` set, it is every that many steps of an env. The envs are
stepped one batched step at a time, so evaluations and the end of the budget fall within
``num_envs`` frames of where they are due. Everything is built from small ``make_*`` builders so
that a variant is a config, never a copied loop.

``Trainer.train`` is the loop; what it calls between the steps is a part of its own module: the collector
(``data.collection.make_collector``, the Ray collectors' too), the replay (``data.replay.make_replay``, the
distributed trainer's too), the counters and the checkpoints
(``checkpoint.RunState``, ``checkpoint.Checkpointer``), the divergence guard (``guard.DivergenceGuard``), the
evaluations and the critic probe with their CSV files (``records``), the bar (``progress``) and the scalars
(``loggers``). The hooks the distributed trainer overrides (``_rollouts``, ``_ingest``, ``_bellman_update``,
``_set_beta``, ``_buffers``) stay here.
"""
from __future__ import annotations

import logging
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

from qtopt_torchrl.allocator import keep_freed_memory
from qtopt_torchrl.bellman import BellmanUpdater
from qtopt_torchrl.checkpoint import Checkpointer, RunState
from qtopt_torchrl.config import (
    check_memory, check_run, finished_message, saved_dataset_is_own, validate, write_atomically,
)
from qtopt_torchrl.data import is_prioritized, route_priorities, set_beta
from qtopt_torchrl.data.collection import collected_steps, collector_state, make_collector, resume_collector
from qtopt_torchrl.data.datasets import save_dataset
from qtopt_torchrl.data.mixing import ONLINE
from qtopt_torchrl.data.nstep import NStepWindows
from qtopt_torchrl.data.replay import LocalBuffers, make_replay
from qtopt_torchrl.envs import action_bounds, check_env_id, env_dims, episode_recorders, make_batched_env, make_env
from qtopt_torchrl.errors import RunInterrupted
from qtopt_torchrl.evaluation import EvalResult, final_eval_seed, make_eval_env, solved_threshold  # noqa: F401
from qtopt_torchrl.fast import Backend
from qtopt_torchrl.guard import Q_BOUND_FACTOR, DivergenceGuard, TrainingDiverged  # noqa: F401
from qtopt_torchrl.loggers import flush as flush_logger, log_scalars, run_logger
from qtopt_torchrl.machine import describe as describe_machine, record_machine
from qtopt_torchrl.modules import CEMConfig, make_actor, make_critic, make_exploration_policy, resolve_device
from qtopt_torchrl.objectives import make_loss, make_optimizer, make_target_updater
from qtopt_torchrl.objectives.stabilizers import Stabilizers
from qtopt_torchrl.progress import Progress
from qtopt_torchrl.records import EVAL_COLUMNS, CriticProbe, Evaluations  # noqa: F401
from qtopt_torchrl.schedule import Schedule, rollouts_ended
from qtopt_torchrl.summary import interrupted_message, recipe_choice, run_summary
from qtopt_torchrl.update import bellman_step, make_update

# (EVAL_COLUMNS, Q_BOUND_FACTOR, TrainingDiverged, final_eval_seed and solved_threshold are imported from here too)
logging.getLogger("torchrl").setLevel(logging.WARNING)  # it logs every storage allocation at INFO
log = logging.getLogger(__name__)


def numerics_line(machine: dict, device: torch.device) -> str:
    """One line at the start of a run: where it runs, in what precision its CEM scores, on how many threads."""
    where = machine["cpu_capability"] if device.type == "cuda" else f"{machine['cpu']} ({machine['cpu_capability']})"
    scorer = "the fused AMX kernel" if machine["fused_kernel"] else (
        "oneDNN" if machine["cem_scoring"] == "bf16" and device.type == "cpu" else "torch")
    return (f"running on {where}: the CEM scores in {machine['cem_scoring']} ({scorer}), "
            f"{machine['threads']} torch thread(s) of {machine['cpu_count']} cores")


def collector_envs(cfg: DictConfig) -> int:
    """Envs the collector steps together (``collector.num_envs``; 1 in configs that predate it)."""
    return int(OmegaConf.select(cfg, "collector.num_envs", default=1))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _counter(name: str) -> property:
    """The trainer's ``name``: its ``RunState``'s (what checkpoints save), read and set as the trainer's own."""
    return property(lambda self: getattr(self.state, name), lambda self, value: setattr(self.state, name, value),
                    doc=f"``RunState.{name}``")


class Trainer:
    """One QT-Opt run in ``run_dir``: builds the components from ``cfg`` and runs the loop.

    Args:
        cfg: the composed config (see ``conf/config.yaml``).
        run_dir: where ``eval.csv``, TensorBoard scalars, the config and checkpoints go.
    """

    plain_updates = True  # the fast update where it applies (the distributed trainer's data buffers are actors)
    collects_here = True  # a collector over self.env (the distributed trainer's collectors are actors)
    frames, updates, train_episodes = _counter("frames"), _counter("updates"), _counter("train_episodes")
    wall_time, reward_max, train_returns = _counter("wall_time"), _counter("reward_max"), _counter("train_returns")

    def __init__(self, cfg: DictConfig, run_dir: str | Path):
        validate(cfg)
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if cfg.threads:
            torch.set_num_threads(int(cfg.threads))
        keep_freed_memory()
        seed_everything(cfg.seed)
        self.device = resolve_device(cfg.device)
        self.episode_cap = cfg.env.max_episode_steps or check_env_id(cfg.env.id).max_episode_steps or 1000
        self.schedule = Schedule.of(cfg, self.episode_cap)  # updates, evaluations, checkpoints, annealing
        self.state = RunState()  # frames, updates, training rollouts, ... (what checkpoints save)

        # Environment and the DNN model / CEM blocks.
        self.num_envs = collector_envs(cfg)
        if self.num_envs == 1:
            self.env = make_env(cfg.env.id, seed=cfg.seed, max_episode_steps=self.episode_cap)
        else:  # one CEM call per step for the whole batch of states
            self.env = make_batched_env(cfg.env.id, self.num_envs, cfg.seed, self.episode_cap, cfg.collector.kind)
        observation_dim, action_dim = env_dims(self.env)
        check_memory(cfg, observation_dim, action_dim)  # (before the buffers: a storage is allocated whole)
        cem = CEMConfig(**cfg.cem)
        self.stabilizers = Stabilizers.of(cfg)  # (issue 20's candidates; all off in vanilla QT-Opt)
        critic = make_critic(
            cfg.agent, observation_dim, action_dim, cfg.exploration, layer_norm=self.stabilizers.layer_norm
        ).to(self.device)
        self.backend = Backend.from_config(cfg.precision, self.device)  # (the fast code, chosen once: fast/backend.py)
        self.actor = make_actor(critic, self.env.action_spec, cem, cfg.precision.cem, backend=self.backend).to(self.device)
        self.policy = make_exploration_policy(self.actor, self.env.action_spec, cfg.exploration).to(self.device)
        # TorchRL's collector, one batched env step a batch (data.collection; none in offline mode)
        self.collector = make_collector(self.env, self.policy, self.device, cfg.data.warmup_frames) if (
            self.collects_here and cfg.data.mode != "offline") else None

        # Loss, targets, optimizer.
        self.loss = make_loss(cfg, critic, self.env.action_spec, cem, cfg.precision.cem, backend=self.backend).to(self.device)
        self.actor.proposal = self.loss.proposal  # (cem.start=proposal: acting starts at the target search's proposal)
        self.target_updater = make_target_updater(cfg, self.loss)
        self.optimizer = make_optimizer(self.loss.parameters(), cfg.optim.lr, self.device, cfg.optim.max_grad_norm)

        # Replay: data buffer(s) -> Bellman updater -> training buffer (any of them prioritized).
        self.per = self.schedule.per
        self.data, self.training_buffer = make_replay(
            cfg, self.per, self.schedule.online_share(0), (observation_dim, action_dim), self.env.action_spec,
            self.stabilizers.n_step, self._buffers(),
        )
        self.bellman = BellmanUpdater(self.loss, self.data, self.training_buffer, cfg.batch_size)
        self.prioritized = any(
            b is not None and is_prioritized(b) for b in [*self.data.buffers, self.training_buffer]
        )
        # One gradient step a call, picked here once: the fast update on plain tensors where every setting allows
        # it, else the general one through the buffers, the loss module and autograd (qtopt_torchrl.update).
        # (Its hooks are looked up at each call: a test may replace them on the trainer.)
        self.update = make_update(
            self.loss, self.optimizer, self.target_updater, self.bellman, cfg.training.gpb,
            bellman_update=lambda: self._bellman_update(), sample=lambda: self.training_buffer.sample(),
            route_priorities=self._route_priorities, fast=self.plain_updates,
        )

        self.eval_env = make_eval_env(cfg.env.id, cfg.eval.episodes, cfg.seed + 10_000, self.episode_cap)
        self.windows = NStepWindows(self.stabilizers.n_step, cfg.gamma)  # n-step returns' pending steps
        self.last_eval: EvalResult | None = None
        self.logger = None
        # The loop's parts: the divergence guard, checkpoints, evaluations and the critic probe (off by default).
        self.guard = DivergenceGuard(cfg, self.run_dir, self.episode_cap, self.loss, self.optimizer, self.data,
                                     self.state)
        self.checkpointer = Checkpointer(self.run_dir, cfg, {
            "loss": self.loss, "optimizer": self.optimizer, "target_updater": self.target_updater}, self.data)
        self.evaluations = Evaluations(cfg, self.run_dir, self.eval_env, self.actor, self.episode_cap, self._log)
        self.probe = CriticProbe.of(cfg, self.run_dir, self._log)  # every diagnose.interval_frames (PyBullet envs)

    def _buffers(self):
        """Where the replay's buffers live (``data.replay``): in this process, on ``self.device``."""
        return LocalBuffers(self.cfg.batch_size, self.device)

    @property
    def data_buffer(self):
        """The online data buffer (``None`` in offline mode)."""
        return self.data.online

    def _rollouts(self):
        """Batched env steps (``[num_envs]`` transitions) from the collector: random actions while the warm-up
        frames last, then the exploring CEM policy; in offline mode, ``None`` forever (nothing is collected)."""
        if self.collector is None:
            while True:
                yield None
        yield from collected_steps(self.collector)

    # ----------------------------------------------------------------------------- the loop
    def train(self) -> EvalResult | None:
        """Run until ``total_frames``; returns the last evaluation."""
        cfg, schedule = self.cfg, self.schedule
        if not self._start():  # (a finished run is left as it is)
            return None
        rollouts = self._rollouts()
        # Offline mode collects nothing: each round of updates_per_rollout updates counts one rollout's
        # worth of frames, so that its curves share both axes (frames, updates) with online and mixed runs.
        offline_frames = schedule.offline_rollout_frames
        progress = self._progress = self._progress_bar(offline_frames)
        start = time.perf_counter()
        try:
            if schedule.evaluation_due(self.frames):
                progress.evaluated(self._evaluate(start).return_mean)
            # (a run resumed from its final checkpoint, killed in the final evaluation, collects nothing more)
            for rollout in rollouts if self.frames < cfg.total_frames else ():
                # 1. Collect: one batched env step (or a remote rollout) into the online data buffer.
                frames, ended = self._ingest(rollout, offline_frames)
                progress.collected(frames)
                # 2-3. For each training rollout that ended: Bellman updates and gradient steps.
                self._anneal()
                if ended and self._ready_to_train():
                    self._train_on_rollouts(ended)
                # 4. Evaluate, probe, checkpoint.
                if schedule.evaluation_due(self.frames):
                    progress.evaluated(self._evaluate(start).return_mean)
                if self.probe is not None and self.probe.due(self.frames):
                    self.probe.run(self)
                due = schedule.checkpoint_due(self.frames, time.perf_counter())
                if due is not None:  # (by frames, or by wall time: a kill of a slow run loses minutes)
                    if due == "frames":  # (before the state is saved: a run resumed from it must not find it due again)
                        schedule.passed_checkpoint_interval()
                    self._checkpoint(start)
                if self.frames >= cfg.total_frames:
                    break
            # 5. The end: the last evaluation and checkpoint, the dataset, the final evaluation, the summary.
            if self.state.eval_frames != self.frames:
                self._evaluate(start)
            self._checkpoint(start)
            if cfg.data.save_dataset:
                self.save_dataset()
            final = self.final_evaluation()
            # the bar's last values are the last evaluation's, and the run says where its results are
            if self.last_eval is not None:  # (None when resumed from the final checkpoint: nothing was evaluated)
                progress.evaluated(self.last_eval.return_mean)
            progress.close()
            self._say_done(final, self._wall_time(start))
        except KeyboardInterrupt:  # Ctrl-C: one line (where it stopped, what is intact, how to resume), in run.log too
            progress.close()
            message = interrupted_message(self.cfg, self.run_dir, self.frames)
            log.warning(message)
            raise RunInterrupted(message) from None
        finally:
            progress.close()
            rollouts.close()
            self.eval_env.close()
            flush_logger(self.logger)
        return self.last_eval

    def _start(self) -> bool:
        """Before the loop: ``check_run``'s refusals, then the resume (or the start again), ``config.yaml``,
        ``machine.json``, the start's lines and the logger; ``False`` for a run already finished."""
        cfg = self.cfg
        start_as = check_run(cfg, self.run_dir)  # refusals come before anything is loaded or written
        if start_as == "finished":
            log.warning(finished_message(cfg, self.run_dir))
            return False
        if start_as == "resume":
            self._resume()
        elif start_as == "restart":  # resume=true in a run killed before its first checkpoint
            log.warning("%s holds no checkpoint yet: the run starts again from frame 0", self.run_dir)
            (self.run_dir / "eval.csv").unlink(missing_ok=True)
        # (after a resume too: config.yaml says the budget this run now has)
        write_atomically(self.run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        machine = describe_machine(self.device, self.backend)
        other_numerics = record_machine(self.run_dir, machine, self.frames)  # (machine.json)
        if other_numerics:
            log.warning(other_numerics)
        if cfg.logging.progress:  # what the numbers and the speed of this run depend on, once, before the bar
            print(numerics_line(machine, self.device), file=sys.stderr, flush=True)
        self.schedule.checkpointed(time.perf_counter())  # (time-based checkpoints count from the start)
        log.info("%s %s (recipe=%s) on %s, seed %d: %d frames into %s", cfg.get("variant_name"), cfg.agent.name,
                 recipe_choice(), cfg.env.id, cfg.seed, cfg.total_frames, self.run_dir)
        if self.data.offline is None and cfg.total_frames <= cfg.data.warmup_frames:
            log.warning(
                "total_frames=%d ends inside the warm-up (data.warmup_frames=%d random frames): the run will make 0 "
                "updates, and its evaluations are of an untrained critic; give total_frames > %d or lower "
                "data.warmup_frames", cfg.total_frames, cfg.data.warmup_frames, cfg.data.warmup_frames)
        self.logger = run_logger(cfg, self.run_dir)
        return True

    def _progress_bar(self, offline_frames: int) -> Progress:
        """The run's bar (``logging.progress``), its time left from the updates a rollout's frames are followed by."""
        from qtopt_torchrl.sweeps import job_label

        cfg = self.cfg
        rollout_frames = offline_frames if cfg.data.mode == "offline" else (cfg.data.rollout_frames or self.episode_cap)
        return Progress.of(cfg, self.frames, self.updates, rollout_frames, self.data.offline is not None,
                           desc=job_label(cfg))

    def _say_done(self, final, wall_time_s: float) -> None:
        """Print the end-of-run summary (``qtopt_torchrl.summary``) and write it to ``run.log``."""
        text = run_summary(self.cfg, self.run_dir, self.frames, self.updates, wall_time_s, self.last_eval, final,
                           self.train_episodes)
        log.info("run finished\n%s", text)
        print(text, flush=True)

    def _wall_time(self, start: float) -> float:
        """The run's seconds of training so far, ``start`` being this process's start of the loop."""
        return self.wall_time + time.perf_counter() - start

    def _anneal(self) -> None:
        """Prioritized replay's beta and a mixed run's online share at this frame (``schedule``)."""
        beta, share = self.schedule.beta(self.frames), self.schedule.online_share(self.frames)
        if beta is not None:
            self._set_beta(beta)
        if share is not None:
            self.data.online_fraction = share

    def _ready_to_train(self) -> bool:
        """Whether the rollouts that just ended are followed by updates: once ``data.warmup_frames`` frames are
        counted (without offline data) and the data buffer holds a batch. The warm-up is the frames this loop has
        counted, not the online buffer's size: a distributed run's collectors write into the buffer before their
        rollouts are counted here, so its size depends on their timing (a run whose evaluation took longer trained
        one rollout more)."""
        cfg = self.cfg
        if self.data.offline is None and self.frames < cfg.data.warmup_frames:
            return False
        return len(self.data) >= cfg.batch_size

    def _train_on_rollouts(self, rollouts: int) -> None:
        """``updates_per_rollout`` gradient steps per ended rollout, ``gpb`` per Bellman update (paper: 32, 1), at
        the learning rate of this frame; then the divergence guard's check of what they did."""
        lr = self.schedule.learning_rate(self.frames)  # (optim.lr_final: the rate of the frame they follow)
        if lr is not None:
            for group in self.optimizer.param_groups:
                group["lr"] = lr
        cfg = self.cfg.training
        losses, q_means, target_means = [], [], []
        first_update = self.updates
        progress, clock, counted = getattr(self, "_progress", None), time.perf_counter(), 0
        for i in range(self.schedule.bellman_updates(rollouts) * cfg.gpb):  # (gpb gradient steps per Bellman update)
            loss, q_mean, target_mean = self.update()
            self.updates += 1
            losses.append(loss), q_means.append(q_mean), target_means.append(target_mean)
            if progress is not None and (i + 1) % 32 == 0:  # (the bar moves during a long run of updates too)
                now = time.perf_counter()
                progress.updated(i + 1 - counted, now - clock)
                clock, counted = now, i + 1
        if progress is not None and len(losses) > counted:
            progress.updated(len(losses) - counted, time.perf_counter() - clock)
        values = torch.stack([torch.stack(losses), torch.stack(q_means), torch.stack(target_means)]).detach()
        self.guard.check(values, first_update)
        loss, q_mean, target_mean = values.mean(1).tolist()
        self._log({"train/loss": loss, "train/q_mean": q_mean, "train/target_mean": target_mean})

    def q_bound(self) -> float:
        """The largest ``|Q|`` a sane critic reaches (``guard.DivergenceGuard.q_bound``)."""
        return self.guard.q_bound()

    # ------------------------------------------------------- hooks (distributed mode overrides them)
    def _ingest(self, rollout, offline_frames: int) -> tuple[int, int]:
        """Take collected frames into the online data buffer and count them (``self.frames``) and the
        training rollouts that ended among them (``self.train_episodes``); returns both counts."""
        if rollout is None:  # offline: a round of updates counts one rollout of offline_frames
            frames, ended = offline_frames, 1
        else:
            frames = rollout.numel()
            ended = rollouts_ended(rollout, self.cfg.data.rollout_frames, (self.frames + frames) // frames)
            transitions = self.windows.transitions(rollout)  # (n-step: those of the step n - 1 back, or None)
            if transitions is not None:
                slots = self.data.extend(transitions.to(self.device))
                if self.loss.search is not None:  # (what the target's search remembers of the slots' old transitions)
                    self.loss.search.forget(ONLINE, slots)
            self.reward_max = max(self.reward_max, rollout["next", "reward"].abs().max().item())  # (q_bound)
        self.frames += frames
        self.train_episodes += ended
        if rollout is not None:
            self._record_training_episodes(rollout.reshape(-1))
        return frames, ended

    def _bellman_update(self) -> TensorDictBase | None:
        """One Bellman update for the general update (``update.bellman_step``): the batch to train on, or
        ``None`` where it went into the training buffer."""
        return bellman_step(self.bellman)

    def _route_priorities(self, batch: TensorDictBase) -> None:
        """After a gradient step: the batch's priorities back to the prioritized buffers it came from."""
        if self.prioritized:
            route_priorities(batch, self.data.buffers, self.training_buffer, self.loss.tensor_keys)

    def _set_beta(self, beta: float) -> None:
        """Set the importance-sampling exponent of every prioritized buffer (annealed by ``schedule.beta``)."""
        set_beta([*self.data.buffers, self.training_buffer], beta)

    # ----------------------------------------------------------------------------- pieces
    def _record_training_episodes(self, rollout) -> None:
        done = rollout["next", "done"].reshape(-1)
        returns = rollout["next", "episode_reward"].reshape(-1)[done]
        self.train_returns.extend(returns.tolist())
        for value in returns.tolist():
            self._log({"train/episode_return": value})

    def _log(self, scalars: dict[str, float]) -> None:
        log_scalars(self.logger, scalars, self.frames)

    def _evaluate(self, start: float) -> EvalResult:
        """A curve evaluation now (``records.Evaluations``); the next is due an interval later."""
        self.last_eval = self.evaluations.curve(self.state, lambda: self._wall_time(start))
        self.schedule.evaluated(self.frames)
        return self.last_eval

    def final_evaluation(self):
        """``eval.final_episodes`` deterministic episodes at the end of the run -> ``final_eval.json``."""
        return self.evaluations.final(self.state)

    def save_dataset(self, path: str | Path | None = None) -> Path:
        """Save the online data buffer as an offline dataset (default: ``data.dataset_path`` or
        ``RUN_DIR/dataset``)."""
        path = Path(path or self.cfg.data.dataset_path or self.run_dir / "dataset")
        transitions = self.data.online.storage[: len(self.data.online)]
        low, high = action_bounds(self.env.action_spec)
        save_dataset(  # (one this run saved before it was resumed is replaced; any other is refused)
            transitions, path, env_id=self.cfg.env.id, frames_collected=self.frames,
            config=OmegaConf.to_container(self.cfg, resolve=True), replace=saved_dataset_is_own(self.cfg, path),
            n_step=self.stabilizers.n_step, gamma=float(self.cfg.gamma), action_low=low, action_high=high,
        )
        log.info("saved %d transitions as a dataset in %s", len(self.data.online), path)
        return path

    # ----------------------------------------------------------------------------- checkpoints
    def _checkpoint(self, start: float) -> None:
        self.guard.check_parameters()  # never a checkpoint of a diverged state
        self.checkpointer.save(self.state, self._wall_time(start), self.schedule, self._env_states())
        self.schedule.checkpointed(time.perf_counter())

    def _resume(self) -> None:
        path = self.checkpointer.resume(self.state, self.schedule, self._restore_env_states)
        self.evaluations.resumed(self.state)  # (eval.csv's and diagnose.csv's rows after it will be written again)
        if self.probe is not None:
            self.probe.resumed(self.frames)
        log.info("resumed from %s at frame %d", path, self.frames)

    def _env_states(self) -> dict:
        """What continues the envs exactly: each training copy's episode so far and the collector's state with its
        carried tensordict (``data.collection``), each evaluation copy's RNG (evaluations start by resetting every
        copy)."""
        train, evaluation = episode_recorders(self.env), episode_recorders(self.eval_env)
        return {
            "train": [r.episode_state() for r in train] if train is not None else None,
            "collector": collector_state(self.collector) if self.collector is not None else None,
            "pending": self.windows.pending,
            "eval_rng": [r.rng_state() for r in evaluation] if evaluation is not None else None,
        }

    def _restore_env_states(self, states: dict | None) -> None:
        train, evaluation = episode_recorders(self.env), episode_recorders(self.eval_env)
        if states is None or states["train"] is None or train is None or len(train) != len(states["train"]):
            log.warning("the checkpoint holds no episode states for these envs: the training envs start new episodes")
            if self.collector is not None:  # (its warm-up counts the run's frames all the same)
                resume_collector(self.collector, None, self.frames)
            return
        for recorder, episode in zip(train, states["train"]):
            recorder.restore(episode)
        if self.collector is not None:  # (a checkpoint of the trainer that stepped its envs itself: its "carry")
            resume_collector(self.collector, states.get("collector") or {"carrier": states.get("carry")}, self.frames)
        self.windows.pending = list(states.get("pending", []))
        if evaluation is not None and states["eval_rng"] is not None and len(evaluation) == len(states["eval_rng"]):
            for recorder, rng in zip(evaluation, states["eval_rng"]):
                recorder.set_rng_state(rng)
