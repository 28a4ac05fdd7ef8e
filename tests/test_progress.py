"""The progress bar's time left comes from the measured rates of frames and of updates, not from frames alone."""
import pytest

from qtopt_torchrl import progress as progress_module
from qtopt_torchrl.progress import Progress


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_time_left_counts_the_updates_to_come_at_their_measured_rate(monkeypatch):
    clock = Clock()
    monkeypatch.setattr(progress_module.time, "perf_counter", clock)
    # 10k warm-up frames at 1,000 frames/s, then rollouts of 1,200 frames (0.1 s) each followed by 1,200 updates
    # at 100 updates/s (12 s): one update per frame after the warm-up
    bar = Progress(100_000, 0, 0, updates_per_frame=1.0, warmup_frames=10_000, threads=1, enabled=False)
    for _ in range(10):
        clock.now += 1.0
        bar.collected(1_000)
    assert bar.eta() is None  # (nothing trained yet: no rate of updates to go by)
    for _ in range(3):
        clock.now += 0.1
        bar.collected(1_200)
        for _ in range(1_200 // 32):
            clock.now += 0.32
            bar.updated(32, 0.32)
        clock.now += 0.16
        bar.updated(1_200 - 32 * (1_200 // 32), 0.16)
    frames_left = 100_000 - 13_600
    # frames at 0.1 s / 1,200 and updates at 0.01 s each: the updates dominate, as in the run
    assert bar.eta() == pytest.approx(frames_left * 0.1 / 1_200 + frames_left * 0.01, rel=1e-6)
    # tqdm's own estimate from frames alone would say (frames left) / (13,600 frames / 47.2 s): 5 min, not 14
    assert bar.eta() > 2.5 * frames_left / (13_600 / clock.now)


def test_the_postfix_shows_the_threads_the_rate_and_the_time_left(monkeypatch):
    clock = Clock()
    monkeypatch.setattr(progress_module.time, "perf_counter", clock)
    bar = Progress(1_000, 0, 0, updates_per_frame=0.5, warmup_frames=0, threads=2, enabled=True, interval=1.0)
    clock.now += 1.0
    bar.collected(100)
    bar.updated(50, 1.0)
    clock.now += 1.0
    bar.evaluated(-3.25)
    shown = bar.bar.postfix
    bar.close()
    assert "eval_return=-3.2" in shown and "threads=2" in shown and "left=" in shown and "updates=50" in shown
    bar = Progress(10**6, 0, 90_000, updates_per_frame=1.0, warmup_frames=0, threads=1, enabled=True)
    shown = bar.bar.postfix
    bar.close()
    assert "updates=90,000" in shown, shown  # (not tqdm's 9e+4)
