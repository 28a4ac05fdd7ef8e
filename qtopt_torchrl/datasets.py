"""Offline datasets from the command line.

    python -m qtopt_torchrl.datasets info DATASET
        the manifest (with the config that made it and each file's size and SHA-256) and simple
        statistics (return per episode, reward range, terminal share), as JSON
    python -m qtopt_torchrl.datasets from-checkpoint RUN_DIR DATASET
        the data buffer of a run's last checkpoint, saved as a dataset
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from qtopt_torchrl.cli import main_guard, silence_c_stdout
from qtopt_torchrl.errors import ConfigError


def dataset_from_checkpoint(run_dir: Path, out: Path) -> dict:
    """Save the data buffer of ``run_dir``'s last checkpoint as the dataset ``out``; returns its manifest."""
    from qtopt_torchrl.checkpoint import find_checkpoint, read_state, verify_checkpoint
    from qtopt_torchrl.data import make_data_buffer
    from qtopt_torchrl.data.datasets import save_dataset
    from qtopt_torchrl.envs import check_spaces

    checkpoint = find_checkpoint(Path(run_dir)) if not (Path(run_dir) / "state.pt").is_file() else Path(run_dir)
    if checkpoint is None:
        raise ConfigError(f"{run_dir} holds no checkpoint to take the data buffer from")
    if not (checkpoint / "data_buffer").is_dir():
        raise ConfigError(f"checkpoint {checkpoint} has no data buffer")
    verify_checkpoint(checkpoint, ("data_buffer",))  # a damaged checkpoint makes no dataset
    state = read_state(checkpoint)
    config = state["config"]
    buffer = make_data_buffer(config["replay"]["capacity"], config["batch_size"])
    buffer.loads(checkpoint / "data_buffer")
    # Uniform or prioritized, the storage is the same; priorities are not kept (the paper saves none).
    transitions = buffer.storage[: len(buffer)]
    spaces = check_spaces(state["env_id"])  # (the action box the dataset's manifest keeps)
    n_step = (config.get("stabilizers") or {}).get("n_step", 1)
    return save_dataset(
        transitions, out, env_id=state["env_id"], frames_collected=state["counters"]["frames"], config=config,
        n_step=n_step, gamma=config.get("gamma"), action_low=spaces.action_low, action_high=spaces.action_high,
    )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m qtopt_torchrl.datasets", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="print a dataset's manifest and statistics")
    info.add_argument("path", type=Path)
    convert = sub.add_parser("from-checkpoint", help="save a run's checkpointed data buffer as a dataset")
    convert.add_argument("run_dir", type=Path)
    convert.add_argument("out", type=Path)
    args = parser.parse_args(argv)
    silence_c_stdout()
    with main_guard():
        from qtopt_torchrl.data.datasets import episode_statistics, load_dataset

        if args.command == "from-checkpoint":
            dataset_from_checkpoint(args.run_dir, args.out)
            args.path = args.out
        transitions, manifest = load_dataset(args.path)  # (checks every file's size and SHA-256)
        # the whole manifest, as the README says: format, env, shapes, size, frames, the config that made
        # it, library versions and each file's size and SHA-256; then the totals and the statistics
        summary = dict(manifest, bytes=sum(f["bytes"] for f in manifest["files"].values()))
        print(json.dumps({"manifest": summary, "statistics": episode_statistics(transitions)}, indent=2))


if __name__ == "__main__":
    main()
