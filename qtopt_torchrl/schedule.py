"""The training schedule, in environment frames: what the loop does when, for the single-process and the
distributed trainer alike (``Trainer.train`` runs it; ``DistributedTrainer`` inherits the loop).

- Updates: ``training.updates_per_rollout`` gradient steps per ended training rollout, ``training.gpb`` per
  Bellman update (the paper: 32 and 1). A rollout is an episode of one env (``rollouts_ended``), whatever
  ``collector.num_envs`` is; offline, a round of updates counts one rollout's worth of frames.
- Evaluations at frame 0 and at every multiple of ``eval.interval_frames`` (the first batched step at or past it).
- Checkpoints every ``checkpoint.interval_frames``, and in between once ``checkpoint.interval_minutes`` of wall
  time have passed since the last one (a kill of a slow run loses minutes, not an interval).
- What is annealed over the fraction of ``total_frames`` done: prioritized replay's beta (``PERConfig.beta``,
  0.4 -> 1), a mixed run's online share of each batch (``OnlineFraction``, 0 -> 0.5 over the first half) and,
  with ``optim.lr_final``, the critic's learning rate (linear from ``optim.lr``). A function of frames rather than
  a ``torch.optim.lr_scheduler`` stepped per update: a resumed run, a sweep's rerun and the distributed trainer
  get the same rate at the same frame with no scheduler state to checkpoint.

Its counters (``next_eval``, ``next_checkpoint``) are saved in checkpoints, so a resumed run keeps the schedule.
"""
from __future__ import annotations

from dataclasses import dataclass

from omegaconf import DictConfig
from tensordict import TensorDictBase

from qtopt_torchrl.data.buffers import PERConfig
from qtopt_torchrl.data.mixing import OnlineFraction


def rollouts_ended(step: TensorDictBase, rollout_frames: int | None = None, steps: int = 0) -> int:
    """Training rollouts that end in ``step`` (one batched env step, ``[num_envs]``, or one env's ``[]``).

    A rollout is an episode (terminated or truncated: a time limit ends one, as in the paper); with
    ``rollout_frames``, it is instead every ``rollout_frames`` steps of each env across episode ends
    (fixed-size rollouts), ``steps`` being the batched steps taken so far, this one included.
    """
    if rollout_frames:
        return step.numel() if steps % rollout_frames == 0 else 0
    return int(step["next", "done"].sum())


def make_per_config(replay_cfg) -> PERConfig | None:
    """Prioritized-replay settings of ``replay=per`` (``None`` for uniform replay)."""
    if replay_cfg.name != "per":
        return None
    return PERConfig(
        alpha=replay_cfg.alpha, beta_start=replay_cfg.beta_start, beta_end=replay_cfg.beta_end, eps=replay_cfg.eps
    )


@dataclass
class Schedule:
    """When a run updates, evaluates and checkpoints, and its annealed quantities, by frames.

    Args:
        total_frames: the budget.
        updates_per_rollout: gradient steps per ended training rollout.
        gpb: gradient steps per Bellman update.
        eval_interval: frames between evaluations.
        checkpoint_interval: frames between checkpoints.
        checkpoint_minutes: wall-time minutes after which a checkpoint is due anyway (``None``: never).
        offline_rollout_frames: the frames a round of updates counts where nothing is collected (offline).
        per: prioritized replay's settings (beta's annealing); ``None`` for uniform replay.
        online_fraction: a mixed run's online share of each batch; ``None`` unless ``data=mixed``.
        lr, lr_final: the critic's learning rate at frame 0 and at ``total_frames`` (``lr_final`` ``None``:
            constant, left to the optimizer).
        next_eval, next_checkpoint: the frames the next evaluation and checkpoint are due at.
    """

    total_frames: int
    updates_per_rollout: int = 32
    gpb: int = 1
    eval_interval: int = 1000
    checkpoint_interval: int = 10_000
    checkpoint_minutes: float | None = None
    offline_rollout_frames: int = 1000
    per: PERConfig | None = None
    online_fraction: OnlineFraction | None = None
    lr: float = 3e-4
    lr_final: float | None = None
    next_eval: int = 0
    next_checkpoint: int | None = None
    last_checkpoint_time: float = 0.0  # (time.perf_counter() of the last checkpoint, or of the run's start)

    def __post_init__(self):
        if self.next_checkpoint is None:
            self.next_checkpoint = self.checkpoint_interval

    @classmethod
    def of(cls, cfg: DictConfig, episode_cap: int) -> Schedule:
        """The schedule of a composed config; ``episode_cap`` is the env's episode length limit."""
        minutes = cfg.checkpoint.get("interval_minutes")
        return cls(
            total_frames=int(cfg.total_frames),
            updates_per_rollout=int(cfg.training.updates_per_rollout),
            gpb=int(cfg.training.gpb),
            eval_interval=int(cfg.eval.interval_frames),
            checkpoint_interval=int(cfg.checkpoint.interval_frames),
            checkpoint_minutes=None if minutes is None else float(minutes),
            offline_rollout_frames=int(cfg.data.rollout_frames or episode_cap),
            per=make_per_config(cfg.replay),
            online_fraction=OnlineFraction(**cfg.data.online_fraction) if cfg.data.mode == "mixed" else None,
            lr=float(cfg.optim.lr),
            lr_final=None if cfg.optim.get("lr_final") is None else float(cfg.optim.lr_final),
        )

    # ------------------------------------------------------------------ annealed quantities
    def progress(self, frames: int) -> float:
        """The fraction of the budget done at ``frames``."""
        return frames / self.total_frames

    def beta(self, frames: int) -> float | None:
        """Prioritized replay's importance-sampling exponent at ``frames`` (``None`` for uniform replay)."""
        return None if self.per is None else self.per.beta(self.progress(frames))

    def online_share(self, frames: int) -> float | None:
        """A mixed run's online share of each batch at ``frames`` (``None`` unless ``data=mixed``)."""
        return None if self.online_fraction is None else self.online_fraction(self.progress(frames))

    def learning_rate(self, frames: int) -> float | None:
        """The critic's learning rate at ``frames``: ``lr`` to ``lr_final`` linearly over the budget, then
        ``lr_final`` (``None`` when the rate is constant)."""
        if self.lr_final is None:
            return None
        return self.lr + (self.lr_final - self.lr) * min(1.0, self.progress(frames))

    # ------------------------------------------------------------------ updates
    def bellman_updates(self, rollouts: int) -> int:
        """Bellman updates due for ``rollouts`` ended training rollouts (each followed by ``gpb`` gradient steps)."""
        return rollouts * self.updates_per_rollout // self.gpb

    # ------------------------------------------------------------------ evaluations and checkpoints
    def evaluation_due(self, frames: int) -> bool:
        return frames >= self.next_eval

    def evaluated(self, frames: int) -> None:
        """An evaluation ran at ``frames``: the next is due at the next multiple of ``eval_interval``."""
        self.next_eval = (frames // self.eval_interval + 1) * self.eval_interval

    def checkpoint_due(self, frames: int, now: float) -> str | None:
        """``"frames"`` when ``next_checkpoint`` is reached, else ``"time"`` when ``checkpoint_minutes`` have
        passed since the last checkpoint, else ``None``."""
        if frames >= self.next_checkpoint:
            return "frames"
        if self.checkpoint_minutes is not None and now - self.last_checkpoint_time >= 60 * self.checkpoint_minutes:
            return "time"
        return None

    def checkpointed(self, now: float) -> None:
        """A checkpoint was written at wall time ``now``."""
        self.last_checkpoint_time = now

    def passed_checkpoint_interval(self) -> None:
        """The checkpoint due by frames was written: the next is one ``checkpoint_interval`` later."""
        self.next_checkpoint += self.checkpoint_interval

    def state_dict(self) -> dict[str, int]:
        """What a checkpoint keeps (under the trainer's ``counters``)."""
        return {"next_eval": self.next_eval, "next_checkpoint": self.next_checkpoint}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.next_eval, self.next_checkpoint = state["next_eval"], state["next_checkpoint"]
