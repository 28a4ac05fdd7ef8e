"""The one collection path (``data.collection``): random warm-up frames, then the policy; no random numbers drawn
before the first step; the warm-up continued by a resumed collector."""
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from qtopt_torchrl.data.collection import collected_steps, collector_state, make_collector, resume_collector
from qtopt_torchrl.envs import make_batched_env


class ZeroAction(nn.Module):
    def __init__(self):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(()))  # (a parameter: the collector checks where the policy lives)

    def forward(self, observation):
        return torch.zeros(*observation.shape[:-1], 1) + self.dummy


def _collector(warmup_frames):
    env = make_batched_env("Pendulum-v1", 2, seed=0, kind="vector")
    policy = TensorDictModule(ZeroAction(), in_keys=["observation"], out_keys=["action"])
    return make_collector(env, policy, torch.device("cpu"), warmup_frames), policy


def test_warm_up_frames_are_random_then_the_policy_acts_on_one_batched_step_at_a_time():
    rng = torch.get_rng_state()
    collector, policy = _collector(warmup_frames=4)
    assert torch.equal(torch.get_rng_state(), rng)  # (a run's random numbers are the old loop's)
    assert collector.policy is policy  # (the module the trainer steps acts)
    steps = collected_steps(collector)
    actions = [next(steps)["action"] for _ in range(4)]
    assert all(a.shape == (2, 1) for a in actions)
    assert (actions[0] != 0).all() and (actions[1] != 0).all()  # 2 steps of 2 envs: the 4 warm-up frames
    assert (actions[2] == 0).all() and (actions[3] == 0).all()
    assert collector_state(collector)["frames"] == 8


def test_a_resumed_collector_continues_the_warm_up_and_the_carried_step():
    collector, _ = _collector(warmup_frames=6)
    steps = collected_steps(collector)
    next(steps), next(steps)
    state = collector_state(collector)
    resumed, _ = _collector(warmup_frames=6)
    resume_collector(resumed, state, frames=4)
    assert resumed._carrier is state["carrier"]
    step = next(collected_steps(resumed))
    assert torch.equal(step["observation"], state["carrier"]["observation"])
    assert (step["step_count"] == 2).all() and (step["action"] != 0).all()  # the third warm-up step
    assert (next(collected_steps(resumed))["action"] == 0).all()
    # a checkpoint's carried tensordict alone (the old loop's "carry"): the warm-up counts the run's frames
    old, _ = _collector(warmup_frames=6)
    resume_collector(old, {"carrier": state["carrier"]}, frames=6)
    assert (next(collected_steps(old))["action"] == 0).all()
