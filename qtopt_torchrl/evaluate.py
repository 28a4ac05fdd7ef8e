"""Evaluate and watch a trained agent.

    python -m qtopt_torchrl.evaluate RUN_DIR_OR_CHECKPOINT [--episodes N] [--seed S]
        [--video PATH.mp4] [--video-episodes K] [--exploration] [--cem SAMPLES,ELITES,ITERATIONS[,INIT_STD]]
        [--cem-output best|mean]

Loads the checkpoint (the run's config comes from its ``config.yaml``, or the one stored in the
checkpoint), evaluates ``N`` episodes with the deterministic policy (mean weights of a noisy
critic; ``--exploration`` turns epsilon or the noise on), prints the statistics of
``final_eval.json`` and can record ``K`` episodes to an MP4 with the env's RGB rendering (PyBullet's
CPU renderer), the camera framed on the robot (``qtopt_torchrl.video``). Without ``--seed`` it plays
the final evaluation's episodes (seed = the run's seed + 20000) and so reproduces ``final_eval.json``.
``--cem 256,16,4`` acts with another CEM than the run's (e.g. whether a finer argmax of the same critic scores
higher; the statistics then carry a ``cem`` entry); a fourth value sets its initial std (``cem.init_std``, in
half-widths of the box: ``64,6,2,0.1`` starts the search narrow around the box's centre); ``--cem-output mean``
acts with the last round's elites' mean instead of the best draw (``cem.output``).
"""
from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import torch
from omegaconf import OmegaConf, open_dict

from qtopt_torchrl.checkpoint import find_checkpoint, read_state, verify_checkpoint
from qtopt_torchrl.cli import main_guard, silence_c_stdout
from qtopt_torchrl.errors import ConfigError


def parse_cem(text: str) -> dict[str, int | float]:
    """``"256,16,4"`` or ``"64,6,2,0.1"`` -> the ``cem`` config's samples, elites, iterations and, if given, initial
    std (one-line error otherwise)."""
    values = text.split(",")
    try:
        if len(values) not in (3, 4):
            raise ValueError
        samples, elites, iterations = (int(v) for v in values[:3])
        init_std = float(values[3]) if len(values) == 4 else None
    except ValueError:
        raise ConfigError(f"--cem={text!r} must be SAMPLES,ELITES,ITERATIONS[,INIT_STD], e.g. 256,16,4") from None
    if not 1 <= elites <= samples or iterations < 1:
        raise ConfigError(f"--cem={text!r}: need 1 <= elites <= samples and iterations >= 1")
    if init_std is not None and not init_std > 0:
        raise ConfigError(f"--cem={text!r}: INIT_STD must be > 0 (half-widths of the action box)")
    out = {"num_samples": samples, "num_elites": elites, "num_iterations": iterations}
    return out | ({"init_std": init_std} if init_std is not None else {})


def load_agent(path: Path, cem: dict | None = None, threads: int | None = None):
    """``(cfg, trainer)`` rebuilt from a run directory or checkpoint, weights loaded (no data buffer); ``cem``
    (``parse_cem``) replaces the run's CEM settings, the acting policy's and the loss's alike; ``threads``, torch's
    threads (``None``: the run's ``threads``, else every core)."""
    from qtopt_torchrl.trainer import Trainer

    path = Path(path)
    checkpoint = path if (path / "state.pt").is_file() or (path / "manifest.json").is_file() else find_checkpoint(path)
    if checkpoint is None:
        raise ConfigError(f"{path} is neither a run directory with a checkpoint nor a checkpoint directory")
    verify_checkpoint(checkpoint)  # every file's size and SHA-256 against the manifest, before reading
    state = read_state(checkpoint)
    cfg = OmegaConf.create(state["config"])
    with open_dict(cfg):
        cfg.resume = False
        cfg.logging.tensorboard = False
    # The agent needs no training data: a mixed or offline run's dataset need not be in place.
    build = copy.deepcopy(cfg)
    with open_dict(build):
        build.data.mode, build.data.offline_path, build.data.save_dataset = "online", None, False
        build.data.warmup_frames = 0
        build.cem.update(cem or {})
        if threads is not None:
            build.threads = threads
    run_dir = checkpoint.parent
    trainer = Trainer(build, run_dir)
    try:
        trainer.loss.load_state_dict(state["loss"])
    except RuntimeError as err:
        first = str(err).strip().splitlines()[0]
        raise ConfigError(f"checkpoint {checkpoint} does not fit its config's critic ({first})") from None
    trainer.frames, trainer.updates = state["counters"]["frames"], state["counters"]["updates"]
    return cfg, trainer


def check_env(cfg, env_id: str | None) -> None:
    if env_id is not None and env_id != cfg.env.id:
        raise ConfigError(f"the checkpoint was trained on {cfg.env.id!r}, not {env_id!r}")


def record_video(trainer, path: Path, episodes: int, seed: int, explore: bool, size=(320, 240)) -> int:
    """Play ``episodes`` episodes with the trainer's policy and write them to ``path`` (MP4), the camera
    framed on the robot (``qtopt_torchrl.video``).

    Returns the number of frames written.
    """
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from qtopt_torchrl.video import record_episodes

    policy = trainer.policy if explore else trainer.actor
    mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC

    def act(obs):
        observation = torch.as_tensor(obs, dtype=torch.float32, device=trainer.device).unsqueeze(0)
        with set_exploration_type(mode), torch.no_grad():
            return policy(TensorDict({"observation": observation}, [1]))["action"][0].cpu().numpy()

    return record_episodes(trainer.cfg.env.id, act, path, episodes, seed, size, trainer.episode_cap)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m qtopt_torchrl.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("path", type=Path, help="a run directory or its checkpoint directory")
    parser.add_argument("--episodes", type=int, default=100, help="episodes to evaluate (default 100)")
    parser.add_argument("--seed", type=int, default=None, help="episode seed (default: the run's final-evaluation seed)")
    parser.add_argument("--video", type=Path, default=None, help="record episodes to this MP4 file")
    parser.add_argument("--video-episodes", type=int, default=1, help="episodes to record (default 1)")
    parser.add_argument("--video-size", default="320x240", help="video width x height (default 320x240)")
    parser.add_argument("--exploration", action="store_true", help="evaluate the exploring policy (epsilon or noise on)")
    parser.add_argument("--env", default=None, help="refuse the checkpoint unless it was trained on this env id")
    parser.add_argument("--json", type=Path, default=None, help="also write the statistics to this JSON file")
    parser.add_argument("--cem", default=None, help="act with this CEM: SAMPLES,ELITES,ITERATIONS[,INIT_STD] (default: the run's)")
    parser.add_argument("--cem-output", choices=("best", "mean"), default=None,
                        help="act with the CEM's best draw or its last elites' mean (default: the run's cem.output)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: the run's threads setting)")
    args = parser.parse_args(argv)
    silence_c_stdout()  # stdout carries the JSON statistics only
    with main_guard():
        if args.episodes < 1:
            raise ConfigError(f"--episodes={args.episodes} must be >= 1")
        if args.threads is not None and args.threads < 1:
            raise ConfigError(f"--threads={args.threads} must be >= 1")
        from qtopt_torchrl.evaluation import (
            dumps_statistics, evaluate_episodes, final_eval_seed, solved_threshold, summarize,
        )

        cem = (parse_cem(args.cem) if args.cem else {}) | ({"output": args.cem_output} if args.cem_output else {})
        cem = cem or None
        cfg, trainer = load_agent(args.path, cem, args.threads)
        check_env(cfg, args.env)
        seed = final_eval_seed(cfg.seed) if args.seed is None else args.seed
        policy = trainer.policy if args.exploration else trainer.actor
        returns, lengths = evaluate_episodes(
            trainer.eval_env, policy, trainer.episode_cap, args.episodes, seed, explore=args.exploration
        )
        result = summarize(
            returns, lengths, solved_threshold(cfg.env.id), frames=trainer.frames, updates=trainer.updates,
            seed=seed, exploration=args.exploration,
        )
        stats = result.to_dict() | ({"cem": cem} if cem else {})
        text = dumps_statistics(stats)
        print(text, end="")
        if args.json:
            args.json.write_text(text)
        if args.video:
            try:
                size = tuple(int(v) for v in args.video_size.lower().split("x"))
                assert len(size) == 2 and min(size) > 0
            except (ValueError, AssertionError):
                raise ConfigError(f"--video-size={args.video_size!r} must look like 320x240") from None
            n = record_video(trainer, args.video, args.video_episodes, seed, args.exploration, size)
            print(f"wrote {args.video} ({n} frames)", file=sys.stderr)
        trainer.eval_env.close()


if __name__ == "__main__":
    main()
