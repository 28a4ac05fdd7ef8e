"""The paper's schedule: updates_per_rollout gradient steps per ended training episode, whatever
collector.num_envs is and however long episodes are; evaluations every eval.interval_frames; offline,
online and mixed runs making the same updates at the same frames."""
import csv
import math

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from qtopt_torchrl.envs import env_dims
from qtopt_torchrl.schedule import rollouts_ended
from qtopt_torchrl.trainer import Trainer

from test_end_to_end import ROOT, TINY


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, "logging.tensorboard=false", *overrides])


def _rows(run_dir):
    with open(run_dir / "eval.csv") as f:
        return list(csv.DictReader(f))


def test_rollouts_end_with_episodes_or_every_rollout_frames():
    done = torch.tensor([[True], [False], [False], [True]])
    step = TensorDict({"next": {"done": done}}, [4])
    assert rollouts_ended(step, None) == 2  # the two episodes that ended
    # fixed-size rollouts: every 20 steps of each env, whatever its episodes do
    assert rollouts_ended(step, 20, steps=40) == 4 and rollouts_ended(step, 20, steps=41) == 0


def test_early_terminating_env_gets_updates_per_episode_and_evaluations_on_time(tmp_path):
    """InvertedPendulum's early episodes end after ~10-30 frames: each gets its 8 updates, with 4 envs
    stepped together, and an evaluation follows every multiple of 50 frames within 4 frames."""
    cfg = _compose(
        "env=inverted_pendulum", "recipe=paper", "collector.num_envs=4", "batch_size=4", "data.warmup_frames=0",
        "total_frames=398", "eval.interval_frames=50", "eval.final_episodes=0", "checkpoint.interval_frames=100000",
    )
    Trainer(cfg, tmp_path).train()
    rows = _rows(tmp_path)
    frames = [int(r["frames"]) for r in rows]
    episodes = [int(r["train_episodes"]) for r in rows]
    updates = [int(r["updates"]) for r in rows]
    # (batch 4 = one batched step: training is ready before any episode can end)
    assert updates == [8 * e for e in episodes]
    assert episodes[-1] >= 398 // 40  # many short episodes, not one per 1000-frame cap
    # the budget is what runs, within num_envs frames
    assert 398 <= frames[-1] < 398 + 4
    for multiple in range(50, 398, 50):
        assert any(multiple <= f < multiple + 4 for f in frames), (multiple, frames)
    # evaluations at 0, every multiple of 50 and at the end: none skipped, none in between
    assert len(rows) == 1 + 398 // 50 + 1


def test_the_tuned_recipe_makes_one_update_per_frame_whatever_the_episodes_lengths(tmp_path):
    """recipe=tuned's rollouts are fixed blocks of frames of each env: on InvertedPendulum, whose early episodes
    end after ~10-30 frames, the updates follow the frames (one per frame, in blocks of 20 here), not the episodes."""
    for mode in ("online", "mixed"):  # the recipe's own values: as many updates per rollout as its frames
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            tuned = compose(config_name="config", overrides=["recipe=tuned", f"data={mode}"])  # (no TINY)
        assert tuned.data.rollout_frames and tuned.training.updates_per_rollout == tuned.data.rollout_frames
    cfg = _compose(
        "env=inverted_pendulum", "recipe=tuned", "collector.num_envs=4", "batch_size=4", "data.warmup_frames=0",
        "data.rollout_frames=20", "training.updates_per_rollout=20", "total_frames=400", "eval.interval_frames=80",
        "eval.final_episodes=0", "checkpoint.interval_frames=100000",
    )
    Trainer(cfg, tmp_path).train()
    rows = _rows(tmp_path)
    # (per episode, as recipe=paper counts, the ~20 short episodes of each env would each bring 20 updates)
    assert [int(r["updates"]) for r in rows] == [int(r["frames"]) // 80 * 80 for r in rows]


@pytest.mark.parametrize("num_envs", [1, 2])
def test_offline_online_and_mixed_make_the_same_updates_at_the_same_frames(tmp_path, num_envs):
    source = tmp_path / "source"
    Trainer(_compose("total_frames=300", "data.save_dataset=true", "eval.final_episodes=0"), source).train()
    dataset = f"data.offline_path={source / 'dataset'}"
    common = [f"collector.num_envs={num_envs}", "total_frames=600", "eval.final_episodes=0", "data.warmup_frames=0"]
    counts = {}
    for mode in ("online", "mixed", "offline"):
        extra = [] if mode == "online" else [f"data={mode}", dataset]
        Trainer(_compose(*common, *extra), tmp_path / mode).train()
        counts[mode] = [(int(r["frames"]), int(r["updates"])) for r in _rows(tmp_path / mode)]
    # Reacher's episodes are 150 frames: four rollouts in 600 frames, 8 updates each, in every mode
    assert counts["online"][-1] == (600, 32)
    assert counts["mixed"] == counts["online"] and counts["offline"] == counts["online"]


def _schedule(*overrides, episode_cap=150):
    from qtopt_torchrl.schedule import Schedule

    return Schedule.of(_compose(*overrides), episode_cap)


def test_schedule_reads_the_config():
    s = _schedule("total_frames=1000", "training.updates_per_rollout=8", "training.gpb=2", "eval.interval_frames=300",
                  "checkpoint.interval_frames=400", "checkpoint.interval_minutes=5")
    assert (s.total_frames, s.updates_per_rollout, s.gpb, s.eval_interval) == (1000, 8, 2, 300)
    assert (s.checkpoint_interval, s.checkpoint_minutes, s.next_eval, s.next_checkpoint) == (400, 5.0, 0, 400)
    assert s.per is None and s.online_fraction is None and s.beta(500) is None and s.online_share(500) is None
    assert s.offline_rollout_frames == 150 and _schedule("data.rollout_frames=20").offline_rollout_frames == 20
    assert s.bellman_updates(3) == 3 * 8 // 2  # (gpb gradient steps follow each Bellman update)


def test_beta_and_the_online_share_anneal_by_frames():
    s = _schedule("total_frames=1000", "replay=per", "data=mixed", "data.offline_path=x")
    assert [s.beta(f) for f in (0, 500, 1000, 2000)] == pytest.approx([0.4, 0.7, 1.0, 1.0])
    # the paper's mixed policy: online share 0 -> 0.5 over the first half, then constant
    assert [s.online_share(f) for f in (0, 250, 500, 900)] == pytest.approx([0.0, 0.25, 0.5, 0.5])


def test_evaluations_at_each_multiple_and_checkpoints_by_frames_or_minutes():
    s = _schedule("eval.interval_frames=50", "checkpoint.interval_frames=100", "checkpoint.interval_minutes=1")
    assert s.evaluation_due(0)
    s.evaluated(0)
    assert not s.evaluation_due(49) and s.evaluation_due(52)
    s.evaluated(52)  # (a batched step past the multiple: the next is still due at the next multiple)
    assert s.next_eval == 100
    s.checkpointed(now=0.0)
    assert s.checkpoint_due(99, now=59.0) is None and s.checkpoint_due(99, now=60.0) == "time"
    assert s.checkpoint_due(100, now=1.0) == "frames"
    s.passed_checkpoint_interval()
    assert s.next_checkpoint == 200
    restored = _schedule("eval.interval_frames=50", "checkpoint.interval_frames=100", "checkpoint.interval_minutes=null")
    restored.load_state_dict(s.state_dict())
    assert (restored.next_eval, restored.next_checkpoint) == (100, 200) and restored.checkpoint_due(150, 1e9) is None


def test_the_learning_rate_anneals_linearly_in_frames_when_lr_final_is_set():
    assert _schedule("optim.lr=1e-3").learning_rate(500) is None  # (the default: constant, the optimizer's own)
    s = _schedule("total_frames=1000", "optim.lr=1e-3", "optim.lr_final=1e-4")
    assert [s.learning_rate(f) for f in (0, 500, 1000, 3000)] == pytest.approx([1e-3, 5.5e-4, 1e-4, 1e-4])


def test_every_update_steps_with_the_learning_rate_of_its_frame(tmp_path):
    """optim.lr_final: each gradient step (the fast path's direct Adam step reads the group's rate) runs at the
    rate of the frame it follows, from lr down to lr_final at the budget's end; without it the rate stays lr."""
    seen = {}
    for name, extra in (("annealed", ["optim.lr_final=1e-4"]), ("constant", [])):
        cfg = _compose("total_frames=900", "optim.lr=1e-3", "eval.final_episodes=0", *extra)
        trainer = Trainer(cfg, tmp_path / name)
        step, rates = trainer.update, []

        def recording_update(trainer=trainer, step=step, rates=rates):
            rates.append((trainer.frames, trainer.optimizer.param_groups[0]["lr"]))
            return step()

        trainer.update = recording_update
        trainer.train()
        seen[name] = rates
    annealed = seen["annealed"]
    assert len(annealed) == 5 * 8  # (8 updates after each episode ending at 300, 450, ..., 900: the warm-up is 300)
    assert [lr for _, lr in annealed] == pytest.approx([1e-3 - 9e-4 * frames / 900 for frames, _ in annealed])
    assert annealed[-1] == (900, pytest.approx(1e-4))
    assert {lr for _, lr in seen["constant"]} == {1e-3}


def test_the_warm_up_counts_the_loops_frames_not_the_buffers_size(tmp_path):
    """A distributed run's collectors fill the online buffer before the trainer counts their rollouts: the
    warm-up gate reads the counted frames, so a buffer already past data.warmup_frames trains no earlier."""
    trainer = Trainer(_compose("data.warmup_frames=300"), tmp_path)
    obs_dim, act_dim = env_dims(trainer.env)
    n = 400
    flags = torch.zeros(n, 1, dtype=torch.bool)
    trainer.data.extend(TensorDict({
        "observation": torch.randn(n, obs_dim), "action": torch.rand(n, act_dim) * 2 - 1,
        "next": {"observation": torch.randn(n, obs_dim), "reward": torch.randn(n, 1),
                 "terminated": flags, "truncated": flags, "done": flags},
    }, [n]))
    assert len(trainer.data) == n > trainer.cfg.data.warmup_frames
    trainer.frames = 0
    assert not trainer._ready_to_train()  # 400 stored, none counted: still warming up
    trainer.frames = 299
    assert not trainer._ready_to_train()
    trainer.frames = 300
    assert trainer._ready_to_train()
