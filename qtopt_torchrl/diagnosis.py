"""Inspect a critic against the truth: Monte-Carlo returns from restored PyBullet states (``diagnose``), on a
checkpoint (the command, ``python -m qtopt_torchrl.diagnose``) or during training (``DiagnosisProbe``).

On states visited by the greedy policy's own episodes (``--episodes`` of them, ``--states`` states spread
evenly over their steps), the simulator's state is saved (PyBullet ``saveBullet`` plus the env's Python-side
state: Reacher's reward is a difference of potentials kept in Python) and restored into ``--actions`` copies
of the env. Copy 0 plays the greedy action ``a* = CEM argmax Q``; the others play uniformly random actions
of the box; every copy then follows the greedy policy. The discounted return of each copy is the true
``Q^pi(s, a)`` of the greedy policy ``pi`` (one sample: the env is deterministic given the state; CEM's
sampling is the only noise). Rollouts run past the episode cap, since the critic bootstraps through
truncation and so estimates the untruncated return: each runs ``H = log(tolerance) / log(gamma)`` steps (the
tail it leaves out weighs ``gamma^H`` of the whole), or until the env terminates.

It reports (a) the overestimation bias ``Q(s, a*) - G(s, a*)`` of the greedy policy (as in the TD3 paper's
figure 1) and (b) the ranking of the ``--actions`` actions per state: Spearman correlation of predicted and
true Q, how often the critic's best is the truly best (chance ``1 / actions``), the true and predicted spread
(max minus min over the actions), and the regret of the critic's pick. JSON on stdout (and ``--json``).
"""
from __future__ import annotations

import copy
import math
import os
import tempfile

import numpy as np
import torch

from qtopt_torchrl.errors import ConfigError

_SKIP = {"physicsClientId", "np_random", "_np_random"}
_PLAIN = (bool, int, float, np.ndarray, np.generic)


def discounted_return(rewards, gamma: float) -> float:
    """``sum_k gamma^k r_k`` of one reward sequence."""
    total = 0.0
    for reward in reversed(list(rewards)):
        total = float(reward) + gamma * total
    return total


def rollout_horizon(gamma: float, tolerance: float) -> int:
    """Steps after which the discounted tail weighs at most ``tolerance``: ``ceil(log tol / log gamma)``."""
    if not 0.0 < tolerance < 1.0:
        raise ConfigError(f"--tolerance={tolerance} must be in (0, 1)")
    if gamma >= 1.0:
        raise ConfigError(f"gamma={gamma}: the Monte-Carlo returns need gamma < 1 to be finite")
    if gamma <= 0.0:
        return 1
    return max(1, math.ceil(math.log(tolerance) / math.log(gamma)))


def spearman(predicted, true) -> float:
    """Spearman rank correlation of two equally long sequences (average ranks for ties; 0 if either is constant)."""
    from scipy.stats import rankdata

    a, b = rankdata(np.asarray(predicted, dtype=float)), rankdata(np.asarray(true, dtype=float))
    a, b = a - a.mean(), b - b.mean()
    denominator = math.sqrt(float((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / denominator) if denominator > 0 else 0.0


def ranking_metrics(predicted, true) -> dict:
    """How well ``predicted`` Q values of one state's actions order them against the ``true`` ones."""
    predicted, true = np.asarray(predicted, dtype=float), np.asarray(true, dtype=float)
    pick = int(predicted.argmax())
    return {
        "spearman": spearman(predicted, true),
        "best_action_agreement": float(true[pick] >= true.max()),  # (a tie with the best counts as best)
        "true_spread": float(true.max() - true.min()),
        "predicted_spread": float(predicted.max() - predicted.min()),
        "regret": float(true.max() - true[pick]),
    }


def summarize_diagnosis(per_state: list[dict], actions: int) -> dict:
    """Means (and medians) over states of the per-state bias and ranking numbers."""
    def stat(key, fn=np.mean):
        return float(fn([s[key] for s in per_state]))

    bias = [s["q_greedy"] - s["return_greedy"] for s in per_state]
    return {
        "greedy": {
            "q_mean": stat("q_greedy"),
            "mc_return_mean": stat("return_greedy"),
            "bias_mean": float(np.mean(bias)),
            "bias_median": float(np.median(bias)),
            "bias_std": float(np.std(bias)),
            "abs_error_mean": float(np.mean(np.abs(bias))),
        },
        "ranking": {
            "spearman_mean": stat("spearman"),
            "spearman_median": stat("spearman", np.median),
            "best_action_agreement": stat("best_action_agreement"),
            "chance_agreement": 1.0 / actions,
            "true_spread_mean": stat("true_spread"),
            "predicted_spread_mean": stat("predicted_spread"),
            "regret_mean": stat("regret"),
        },
    }


class SimState:
    """A PyBullet env's saved state: the physics (a ``.bullet`` file any copy of the env can restore) and the
    plain Python attributes of the env and its robot that its rewards read (Reacher: ``potential``)."""

    def __init__(self, env, directory: str, index: int):
        base = env.unwrapped
        self.path = os.path.join(directory, f"state{index}.bullet")
        base._p.saveBullet(self.path)
        self.attributes = {owner: _plain_attributes(obj) for owner, obj in (("env", base), ("robot", base.robot))}

    def restore(self, env) -> None:
        """Put ``env`` (any copy built the same way) in this state."""
        base = env.unwrapped
        base._p.restoreState(fileName=self.path)
        for owner, obj in (("env", base), ("robot", base.robot)):
            for name, value in self.attributes[owner].items():
                setattr(obj, name, copy.deepcopy(value))


def _plain_attributes(obj) -> dict:
    return {
        name: copy.deepcopy(value) for name, value in vars(obj).items()
        if name not in _SKIP and isinstance(value, _PLAIN)
    }


def make_pybullet_env(env_id: str):
    """A raw Gymnasium env of ``env_id`` with no time limit (rollouts run past the cap), or a one-line error."""
    import gymnasium as gym

    from qtopt_torchrl.envs import check_env_id, quiet_stdout

    check_env_id(env_id)
    with quiet_stdout():
        env = gym.make(env_id).unwrapped
        env.reset(seed=0)  # (a PyBullet env connects its physics client at its first reset)
    if not hasattr(env, "_p") or not hasattr(env, "robot"):
        env.close()
        raise ConfigError(f"env {env_id!r} is not a PyBullet env: the diagnostic restores PyBullet states")
    return env


def rollout_returns(envs, state: SimState, first_actions: np.ndarray, act, gamma: float, horizon: int) -> np.ndarray:
    """Discounted returns of each copy in ``envs`` restored to ``state``: ``first_actions[i]``, then ``act``.

    Args:
        envs: copies of the env, one per first action.
        first_actions: ``[N, A]`` action of each copy's first step.
        act: greedy policy, ``[N, obs] -> [N, A]`` numpy arrays.
        horizon: steps per rollout (fewer where the env terminates).
    """
    n = len(first_actions)
    for env in envs[:n]:
        state.restore(env)
    returns, weight = np.zeros(n), 1.0
    alive = np.ones(n, dtype=bool)
    actions = np.asarray(first_actions, dtype=np.float32)
    observations = np.zeros((n, envs[0].observation_space.shape[0]), dtype=np.float32)
    for step in range(horizon):
        for i in np.flatnonzero(alive):
            obs, reward, terminated, _, _ = envs[i].step(actions[i])
            returns[i] += weight * reward
            observations[i] = obs
            alive[i] = not terminated
        weight *= gamma
        if not alive.any() or step == horizon - 1:
            break
        actions = act(observations)
    return returns


def diagnose(trainer, states: int = 40, actions: int = 9, episodes: int = 4, seed: int = 0,
             tolerance: float = 1e-3, per_state: bool = False) -> dict:
    """The bias and ranking diagnosis of ``trainer``'s critic (see the module's docstring).

    Args:
        trainer: a ``Trainer`` with its weights loaded (``evaluate.load_agent``).
        states: states probed, spread evenly over the greedy episodes' steps.
        actions: actions per state: the greedy one and ``actions - 1`` uniform in the box.
        episodes: greedy episodes the states are drawn from.
        seed: seeds the episodes' env, the random actions and the CEM's sampling.
        tolerance: discounted weight of the return left out after the rollout horizon.
        per_state: also return each state's numbers.
    """
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from qtopt_torchrl.modules import network_of

    if states < 1 or actions < 2 or episodes < 1:
        raise ConfigError(f"--states={states}, --actions={actions}, --episodes={episodes}: need >= 1, >= 2, >= 1")
    cfg = trainer.cfg
    gamma, horizon = float(cfg.gamma), rollout_horizon(float(cfg.gamma), tolerance)
    cap = trainer.episode_cap
    loss = trainer.loss
    network = network_of(loss.value_network)
    device = trainer.device

    def act(observations: np.ndarray) -> np.ndarray:
        obs = torch.as_tensor(observations, dtype=torch.float32, device=device)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            out = trainer.actor(TensorDict({"observation": obs}, [obs.shape[0]]))
        return out["action"].cpu().numpy()

    def q_values(observation: np.ndarray, candidate_actions: np.ndarray) -> np.ndarray:
        obs = torch.as_tensor(observation, dtype=torch.float32, device=device).expand(len(candidate_actions), -1)
        a = torch.as_tensor(candidate_actions, dtype=torch.float32, device=device)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad(), loss.params_in(loss.value_network_params):
            return network(obs, a).reshape(-1).cpu().numpy()

    env = make_pybullet_env(cfg.env.id)
    copies = [make_pybullet_env(cfg.env.id) for _ in range(actions)]
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(seed)
    per_episode = [states // episodes + (i < states % episodes) for i in range(episodes)]
    results = []
    with torch.random.fork_rng(devices=[]), tempfile.TemporaryDirectory() as directory:
        torch.manual_seed(seed)
        for episode, count in enumerate(per_episode):
            if count == 0:
                continue
            probe_steps = set(np.linspace(0, cap - 1, count).round().astype(int).tolist())
            obs, _ = env.reset(seed=seed + episode)
            for t in range(cap):
                if t in probe_steps:
                    state = SimState(env, directory, len(results))
                    a_star = act(obs[None])[0]
                    candidates = np.concatenate([a_star[None], rng.uniform(low, high, (actions - 1, len(low)))])
                    true_q = rollout_returns(copies, state, candidates, act, gamma, horizon)
                    predicted = q_values(obs, candidates)
                    results.append({
                        "episode": episode, "step": t, "q_greedy": float(predicted[0]),
                        "return_greedy": float(true_q[0]), **ranking_metrics(predicted, true_q),
                    })
                obs, _, terminated, _, _ = env.step(a_star if t in probe_steps else act(obs[None])[0])
                if terminated:
                    break
    for e in (env, *copies):
        e.close()
    out = {
        "env_id": cfg.env.id, "frames": trainer.frames, "updates": trainer.updates, "gamma": gamma,
        "horizon": horizon, "tail_weight": gamma**horizon, "states": len(results), "actions_per_state": actions,
        "episodes": episodes, "seed": seed, **summarize_diagnosis(results, actions),
    }
    if per_state:
        out["per_state"] = results
    return out


# ------------------------------------------------------------------ the periodic probe during training
PROBE_COLUMNS = ("frames", "updates", "bias_mean", "bias_median", "abs_error_mean", "spearman_mean",
                 "spearman_median", "best_action_agreement", "chance_agreement", "true_spread_mean",
                 "predicted_spread_mean", "regret_mean", "seconds")


class DiagnosisProbe:
    """``diagnose`` run during training every ``diagnose.interval_frames`` frames (``conf/config.yaml``:
    ``diagnose``): its numbers go to ``RUN_DIR/diagnose.csv`` (``PROBE_COLUMNS``), TensorBoard (``diagnose/*``)
    and ``run.log``. The probe forks torch's generator and keeps its own NumPy one, so a run's training is the
    same with the probe on or off (``tests/test_diagnose.py``). Each probe uses seed ``seed + 30000 + frames``.

    Args:
        interval_frames: frames between probes (the first after ``interval_frames``; a resumed run probes at the
            next multiple).
        states, actions, episodes, tolerance: as ``diagnose``.
    """

    def __init__(self, interval_frames: int, states: int = 10, actions: int = 5, episodes: int = 2,
                 tolerance: float = 1e-3):
        self.interval, self.states, self.actions = int(interval_frames), int(states), int(actions)
        self.episodes, self.tolerance = int(episodes), float(tolerance)
        self.next = self.interval

    @classmethod
    def of(cls, cfg) -> "DiagnosisProbe | None":
        """The probe ``cfg.diagnose`` asks for, ``None`` when it is off (or the config predates it)."""
        from omegaconf import OmegaConf

        settings = OmegaConf.select(cfg, "diagnose", default=None)
        if settings is None or settings.get("interval_frames") is None:
            return None
        return cls(settings.interval_frames, settings.states, settings.actions, settings.episodes,
                   settings.tolerance)

    def due(self, frames: int) -> bool:
        return frames >= self.next

    def run(self, trainer) -> dict:
        """Probe ``trainer``'s critic now: the row written to ``diagnose.csv``."""
        import time

        start = time.perf_counter()
        self.scheduled_after(trainer.frames)
        result = diagnose(trainer, self.states, self.actions, self.episodes,
                          seed=int(trainer.cfg.seed) + 30_000 + trainer.frames, tolerance=self.tolerance)
        return {"frames": trainer.frames, "updates": trainer.updates,
                **{k: v for k, v in result["greedy"].items() if k in PROBE_COLUMNS},
                **{k: v for k, v in result["ranking"].items() if k in PROBE_COLUMNS},
                "seconds": round(time.perf_counter() - start, 2)}

    def scheduled_after(self, frames: int) -> None:
        """A probe ran (or the run resumed) at ``frames``: the next is due at the next multiple of the interval."""
        self.next = (frames // self.interval + 1) * self.interval
