"""The run's progress bar: frames, the last evaluation's return, updates and their rate, threads, and the time left.

tqdm's own estimate divides the frames left by the frame rate so far, which misleads twice in this loop: the
warm-up's random frames come 10-100x faster than trained ones, and frames arrive in bursts between long runs of
updates (one rollout of 8 envs ends in 1,200 updates). ``Progress`` measures the two rates apart, the seconds per
frame outside the updates (stepping, acting, evaluating) and the seconds per update, and estimates what is left as
``frames left x seconds a frame + updates left x seconds an update``, with the updates left from the schedule's
updates per frame. The postfix refreshes at least every ``interval`` seconds, during a long run of updates too.
"""
from __future__ import annotations

import sys
import time

from tqdm import tqdm


def _duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


class Progress:
    """The bar of one run (``logging.progress``).

    Args:
        total, frames, updates: the budget, and the frames and updates done so far (a resumed run's).
        updates_per_frame: gradient updates the schedule makes per frame once the warm-up is over.
        warmup_frames: frames before the first update (random actions, no updates).
        threads: torch's threads, shown on the bar.
        desc: the bar's label (a sweep job's), or ``None``.
        enabled: ``False``: no bar (the counters are still kept).
        interval: the most seconds between two refreshes of the postfix (default: 3 on a terminal, 30 into a log).
    """

    def __init__(self, total: int, frames: int, updates: int, updates_per_frame: float, warmup_frames: int,
                 threads: int, desc: str | None = None, enabled: bool = True, interval: float | None = None):
        self.total, self.frames, self.updates = total, frames, updates
        self.updates_per_frame, self.warmup_frames, self.threads = updates_per_frame, warmup_frames, threads
        tty = sys.stderr.isatty()
        self.interval = interval if interval is not None else (3.0 if tty else 30.0)
        self.eval_return: float | None = None
        self.frame_seconds = self.update_seconds = 0.0  # measured since this process started the run
        self.frames_timed = self.updates_timed = 0
        self._since = self._shown = time.perf_counter()
        self._recent = (self._since, updates)  # (time, updates) of the last rate shown
        self.bar = tqdm(total=total, initial=frames, unit="frame", dynamic_ncols=True, desc=desc, disable=not enabled,
                        mininterval=1.0 if tty else 30.0, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")
        self.refresh(force=True)

    @classmethod
    def of(cls, cfg, frames: int, updates: int, rollout_frames: int, offline_data: bool,
           desc: str | None = None) -> Progress:
        """The bar of the run ``cfg`` (``logging.progress``) from ``frames`` and ``updates`` on: the schedule's
        ``training.updates_per_rollout`` updates per ``rollout_frames`` frames (episodes that end early make it
        more) once the ``data.warmup_frames`` are in (none with offline data), on torch's threads."""
        import torch

        return cls(cfg.total_frames, frames, updates, cfg.training.updates_per_rollout / rollout_frames,
                   0 if offline_data else cfg.data.warmup_frames, torch.get_num_threads(), desc=desc,
                   enabled=cfg.logging.progress)

    def collected(self, frames: int) -> None:
        """``frames`` more frames, everything since the last call but updates counting as their time."""
        now = time.perf_counter()
        if self.frames >= self.warmup_frames:  # (the warm-up's random frames say nothing of the rate to come)
            self.frame_seconds += now - self._since
            self.frames_timed += frames
        self._since = now
        self.frames += frames
        self.bar.update(frames)
        self.refresh()

    def updated(self, updates: int, seconds: float) -> None:
        """``updates`` more gradient updates, which took ``seconds`` (called during a long run of them too)."""
        self.updates += updates
        self.updates_timed += updates
        self.update_seconds += seconds
        self._since += seconds  # (that time is the updates', not the next frames')
        self.refresh()

    def evaluated(self, return_mean: float) -> None:
        self.eval_return = return_mean
        self.refresh(force=True)

    def eta(self) -> float | None:
        """Seconds left, from the rates measured so far; ``None`` before both are measured (where both are needed)."""
        frames_left = max(self.total - self.frames, 0)
        updates_left = self.updates_per_frame * max(self.total - max(self.frames, self.warmup_frames), 0)
        if (frames_left and not self.frames_timed) or (updates_left and not self.updates_timed):
            return None
        per_frame = self.frame_seconds / self.frames_timed if self.frames_timed else 0.0
        per_update = self.update_seconds / self.updates_timed if self.updates_timed else 0.0
        return frames_left * per_frame + updates_left * per_update

    def refresh(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._shown < self.interval:
            return
        then, updates_then = self._recent
        rate = (self.updates - updates_then) / max(now - then, 1e-9)
        self._recent, self._shown = (now, self.updates), now
        eta = self.eta()
        postfix = {}
        if self.eval_return is not None:
            postfix["eval_return"] = f"{self.eval_return:.1f}"
        # (strings: tqdm writes a number such as 90000 as 9e+4)
        postfix.update(updates=f"{self.updates:,}", updates_per_s=f"{rate:.1f}", threads=str(self.threads),
                       left=_duration(eta) if eta is not None else "?")
        self.bar.set_postfix(postfix, refresh=True)

    def close(self) -> None:
        self.bar.close()
