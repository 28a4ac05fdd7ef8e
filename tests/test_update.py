"""The trainer's one update (``qtopt_torchrl.update.make_update``): every setting the general update reads either
works on the fast update (``fast.update.PlainUpdate``: its steps are the general update's, to fp32 precision) or
keeps the fast update from being picked. A setting added to the general path without either fails here."""
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from test_plain_update import _state, _transitions

from qtopt_torchrl.fast.update import PlainUpdate
from qtopt_torchrl.trainer import Trainer
from qtopt_torchrl.update import GeneralUpdate

CONF = Path(__file__).resolve().parents[1] / "conf"
SMALL = ("collector.num_envs=1", "batch_size=32", "agent.hidden_sizes=[32,32]", "threads=1", "logging.tensorboard=false",
         "replay.capacity=2000", "eval.episodes=1", "eval.final_episodes=0")

# The keys of conf/ the update reads (the loss, its targets, the replay, the exploration's critic, the schedule of
# Bellman updates and gradient steps, the optimizer, the target networks, the CEM, the precision, the agent).
SETTINGS = [
    (),
    ("loss=mse",), ("loss=pal",), ("loss.kappa=0.5",), ("gamma=0.5",),
    ("replay=per",), ("replay=per", "replay.prioritize=training"), ("replay=per", "replay.prioritize=both"),
    ("exploration=noisy",), ("exploration.epsilon=0.5",),
    ("stabilizers.target_noise=0.2",), ("stabilizers.target_noise_clip=0.1",), ("stabilizers.twin=true",),
    ("stabilizers.n_step=3",), ("stabilizers.layer_norm=true",),
    ("training.gpb=2",), ("training.buffer_size=64",), ("training.updates_per_rollout=8",),
    ("optim.lr=1e-3",), ("optim.max_grad_norm=null",), ("optim.max_grad_norm=0.01",),
    ("target.tau=0.5",), ("target.lag=1",),
    ("cem.num_samples=16", "cem.num_elites=3"), ("cem.num_iterations=3",), ("cem.init_std=0.5", "cem.std_floor=0.1"),
    ("precision.cem=fp32",), ("precision.cem=bf16",), ("precision.fused=false",), ("precision.compile=true",),
    ("agent=q2r_opt",), ("agent=q2f_opt",), ("agent.hidden_sizes=[48]",),
    ("data=mixed",),
    ("search.kind=memory",), ("cem.refit=raw",), ("recipe=lean",), ("recipe=lean_proposal",),
]


class GeneralTrainer(Trainer):
    plain_updates = False  # the general update whatever the settings


def _trainer(cls, overrides, tmp_path):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*SMALL, *overrides])
    trainer = cls(cfg, tmp_path / cls.__name__)
    trainer.data.extend(_transitions(500, seed=1))
    return trainer


@pytest.mark.parametrize("overrides", SETTINGS, ids=lambda o: " ".join(o) or "defaults")
def test_every_setting_works_on_the_fast_update_or_turns_it_off(overrides, tmp_path):
    if "data=mixed" in overrides:  # (a dataset for the offline half)
        from qtopt_torchrl.data.datasets import save_dataset

        save_dataset(_transitions(300, seed=2), tmp_path / "dataset", env_id="ReacherBulletEnv-v0")
        overrides = (*overrides, f"data.offline_path={tmp_path / 'dataset'}")
    fast = _trainer(Trainer, overrides, tmp_path)
    fast.eval_env.close()
    if not isinstance(fast.update, PlainUpdate):
        assert isinstance(fast.update, GeneralUpdate)
        from qtopt_torchrl.fast.kernel import _library

        if _library() is None:  # (then no setting takes it: nothing was compared)
            pytest.skip("the fast update needs the fused AMX kernel, which this CPU cannot run: the setting built "
                        "the general update, and nothing was compared")
        return  # the setting turns the fast update off
    general = _trainer(GeneralTrainer, overrides, tmp_path)
    general.eval_env.close()
    assert isinstance(general.update, GeneralUpdate)
    for seed in (3, 4):
        torch.manual_seed(seed)
        got = fast.update()
        torch.manual_seed(seed)
        want = general.update()
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)
    for g, w in zip(_state(fast.loss), _state(general.loss)):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5 * w.abs().max().item())


def test_the_default_configuration_takes_the_fast_update_where_the_kernel_runs(tmp_path):
    from qtopt_torchrl.fast.kernel import _library

    trainer = _trainer(Trainer, (), tmp_path)
    trainer.eval_env.close()
    assert isinstance(trainer.update, PlainUpdate) == (_library() is not None)
