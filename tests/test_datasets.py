"""Offline datasets (save/load, manifest checks, statistics) and the mixed/offline data modes."""
import json
import os
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict

from qtopt_torchrl.data import make_data_buffer
from qtopt_torchrl.data.datasets import episode_statistics, load_dataset, save_dataset
from qtopt_torchrl.data.mixing import OFFLINE, ONLINE, MixedReplay, OnlineFraction
from qtopt_torchrl.errors import ConfigError

from test_end_to_end import ROOT, _rows, _run


def _transitions(n=300, episode=50):
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[episode - 1 :: episode] = True
    return TensorDict(
        {
            "observation": torch.randn(n, 9),
            "action": torch.rand(n, 2) * 2 - 1,
            "next": {
                "observation": torch.randn(n, 9),
                "reward": torch.ones(n, 1) * 0.5,
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
                "truncated": done.clone(),
                "done": done,
            },
        },
        [n],
    )


def _tree(path):
    return {p: p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_round_trip_identical_tensors_and_manifest(tmp_path):
    data = _transitions()
    manifest = save_dataset(data, tmp_path / "ds", env_id="ReacherBulletEnv-v0", frames_collected=300, config={"seed": 1})
    loaded, read = load_dataset(tmp_path / "ds", env_id="ReacherBulletEnv-v0", observation_dim=9, action_dim=2)
    assert read == json.loads((tmp_path / "ds" / "manifest.json").read_text()) == manifest
    assert manifest["num_transitions"] == 300 and manifest["observation"] == {"shape": [9], "dtype": "float32"}
    assert manifest["action"]["shape"] == [2] and manifest["frames_collected"] == 300
    assert set(manifest["versions"]) >= {"torch", "torchrl", "tensordict", "qtopt_torchrl"}
    for key in data.keys(True, True):
        assert loaded[key].dtype == data[key].dtype and torch.equal(loaded[key], data[key]), key
    stats = episode_statistics(loaded)
    assert stats["episodes"] == 6 and stats["return_mean"] == pytest.approx(25.0) and stats["terminal_share"] == 0.0


def test_save_refuses_to_overwrite(tmp_path):
    save_dataset(_transitions(), tmp_path / "ds", env_id="X-v0")
    before = _tree(tmp_path / "ds")
    with pytest.raises(ConfigError, match="already exists"):
        save_dataset(_transitions(), tmp_path / "ds", env_id="X-v0")
    assert _tree(tmp_path / "ds") == before


@pytest.mark.parametrize(
    "damage, message",
    [
        ("env", "was collected on 'ReacherBulletEnv-v0', not on 'HopperBulletEnv-v0'"),
        ("shape", "has observation shape [9], the env has [15]"),
        ("truncate", "is truncated or altered"),
        ("flip", "does not match its SHA-256 in manifest.json"),
        ("delete", "is missing"),
        ("manifest", "is not a dataset: it has no manifest.json"),
        ("version", "has format version 99"),
        ("no key", "manifest.json has no 'num_transitions'"),
        ("no files", "manifest.json lists no transitions/meta.json (files: 0)"),
        ("no meta.json", "is missing transitions/meta.json"),
        ("nothing", "does not exist"),
    ],
)
def test_bad_datasets_give_one_line_and_are_not_modified(tmp_path, damage, message):
    path = tmp_path / "ds"
    save_dataset(_transitions(), path, env_id="ReacherBulletEnv-v0")
    target = path / "transitions" / "observation.memmap"
    kwargs = {"env_id": "ReacherBulletEnv-v0"}
    if damage == "env":
        kwargs = {"env_id": "HopperBulletEnv-v0"}
    elif damage == "shape":
        kwargs["observation_dim"] = 15
    elif damage == "truncate":
        os.truncate(target, 100)
    elif damage == "flip":
        raw = bytearray(target.read_bytes())
        raw[10] ^= 0xFF
        target.write_bytes(bytes(raw))
    elif damage == "delete":
        target.unlink()
    elif damage == "manifest":
        (path / "manifest.json").unlink()
    elif damage == "version":
        manifest = json.loads((path / "manifest.json").read_text())
        (path / "manifest.json").write_text(json.dumps({**manifest, "format_version": 99}))
    elif damage in ("no key", "no files"):
        manifest = json.loads((path / "manifest.json").read_text())
        manifest = {k: v for k, v in manifest.items() if k != "num_transitions"} if damage == "no key" else {
            **manifest, "files": {}}
        (path / "manifest.json").write_text(json.dumps(manifest))
    elif damage == "no meta.json":
        (path / "transitions" / "meta.json").unlink()
    elif damage == "nothing":
        path = tmp_path / "absent"
    before = _tree(path) if path.exists() else {}
    with pytest.raises(ConfigError) as err:
        load_dataset(path, **kwargs)
    assert message in str(err.value) and "\n" not in str(err.value)
    assert (_tree(path) if path.exists() else {}) == before  # a failed load changes nothing on disk


def test_online_fraction_schedule():
    schedule = OnlineFraction(start=0.0, end=0.5, ramp_fraction=0.5)
    assert schedule(0.0) == 0.0 and schedule(0.25) == pytest.approx(0.25) and schedule(0.5) == 0.5
    assert schedule(0.75) == 0.5 and schedule(1.0) == 0.5
    assert OnlineFraction(0.2, 0.8, 0.0)(0.0) == 0.8


@pytest.mark.parametrize("fraction, n_online", [(0.0, 0), (0.25, 16), (0.5, 32), (0.3, 19)])
def test_exact_online_offline_split_per_batch(fraction, n_online):
    online, offline = make_data_buffer(1000, 64), make_data_buffer(1000, 64)
    online.extend(_transitions(100))
    offline.extend(_transitions(500))
    mixed = MixedReplay(online, offline, online_fraction=fraction)
    for _ in range(5):
        batch = mixed.sample(64)
        assert (batch["data_source"] == ONLINE).sum() == n_online
        assert (batch["data_source"] == OFFLINE).sum() == 64 - n_online
        online_index = batch["data_index"][batch["data_source"] == ONLINE]
        assert (online_index < 100).all()
    # Until something is collected, everything comes from the offline buffer.
    assert MixedReplay(make_data_buffer(10, 8), offline, 0.5).online_count(64) == 0


def _make_dataset(tmp_path):
    run = tmp_path / "source"
    proc = _run(run, "total_frames=450", "data.save_dataset=true")
    assert proc.returncode == 0, proc.stderr[-2000:]
    return run / "dataset"


def test_recipe_online_then_mixed_then_offline(tmp_path):
    dataset = _make_dataset(tmp_path)
    info = subprocess.run([sys.executable, "-m", "qtopt_torchrl.datasets", "info", str(dataset)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert info.returncode == 0, info.stderr[-2000:]
    summary = json.loads(info.stdout)
    assert summary["manifest"]["num_transitions"] == 450 and summary["manifest"]["env_id"] == "ReacherBulletEnv-v0"
    assert summary["statistics"]["episodes"] == 3
    # what the README says info prints: the config that made it and each file's size and SHA-256
    assert summary["manifest"]["config"]["seed"] == 133156 and summary["manifest"]["config"]["total_frames"] == 450
    files = summary["manifest"]["files"]
    assert files and all(len(f["sha256"]) == 64 and f["bytes"] > 0 for f in files.values())
    assert summary["manifest"]["bytes"] == sum(f["bytes"] for f in files.values())

    for mode in ("mixed", "offline"):
        run = tmp_path / mode
        proc = _run(run, "total_frames=450", f"data={mode}", f"data.offline_path={dataset}",
                    "replay=per", "replay.prioritize=data")
        assert proc.returncode == 0, proc.stderr[-2000:]
        rows = _rows(run)
        assert int(rows[-1]["frames"]) == 450 and int(rows[-1]["updates"]) == 3 * 8  # trains from the first rollout
    # A dataset from another env is refused before training, with one line.
    proc = _run(tmp_path / "wrong", "env=hopper", "data=mixed", f"data.offline_path={dataset}")
    assert proc.returncode == 2 and "was collected on 'ReacherBulletEnv-v0', not on 'HopperBulletEnv-v0'" in proc.stderr


def test_dataset_from_checkpoint(tmp_path):
    run = tmp_path / "run"
    assert _run(run, "total_frames=300").returncode == 0
    out = tmp_path / "from_ckpt"
    proc = subprocess.run([sys.executable, "-m", "qtopt_torchrl.datasets", "from-checkpoint", str(run), str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    transitions, manifest = load_dataset(out, env_id="ReacherBulletEnv-v0")
    assert manifest["num_transitions"] == 300 and manifest["frames_collected"] == 300


def test_mixed_mode_with_the_other_options(tmp_path):
    dataset = _make_dataset(tmp_path)
    from hydra import compose, initialize_config_dir

    from qtopt_torchrl.trainer import Trainer
    from test_end_to_end import TINY

    for i, extra in enumerate([
        ["agent=q2f_opt", "exploration=noisy", "loss=pal", "agent.num_taus=8", "agent.num_target_taus=8",
         "agent.num_scoring_taus=4", "agent.hidden_sizes=[16,16]"],
        ["agent=q2r_opt", "replay=per", "replay.prioritize=both", "agent.num_quantiles=8"],
        ["loss=mse", "replay=per", "replay.prioritize=training"],
    ]):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose(config_name="config", overrides=[*TINY, "total_frames=300", "data=mixed",
                                                           f"data.offline_path={dataset}", "logging.tensorboard=false", *extra])
        Trainer(cfg, tmp_path / f"run{i}").train()
        assert int(_rows(tmp_path / f"run{i}")[-1]["updates"]) == 2 * 8
