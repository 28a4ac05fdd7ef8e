"""Load time and resident memory of offline datasets: 500k Reacher-sized and HalfCheetah-sized transitions.

For each size: write a synthetic dataset (the library's save_dataset), then in a fresh process measure
(1) ``load_dataset`` with its checks (sizes + SHA-256) and (2) filling the offline replay buffer the mixed
mode samples from, with the process's resident memory after each step (the copy in the buffer is what mixed mode keeps). The baseline is the raw
size of the transitions in memory.

Usage: python benchmarks/bench_dataset.py [--transitions 500000] [--dir /tmp/qtopt-bench-datasets]
The last line is ``reacher_load_s=<x> halfcheetah_load_s=<y> rss_over_raw=<z>``.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from qtopt_torchrl.data.datasets import save_dataset  # noqa: E402
from tensordict import TensorDict  # noqa: E402

SIZES = {"reacher": (9, 2), "halfcheetah": (26, 6)}

PROBE = r"""
import json, sys, time
sys.path.insert(0, sys.argv[2])
from qtopt_torchrl.data.datasets import load_dataset
from qtopt_torchrl.data import make_data_buffer
import os
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20  # MiB, current
base = rss()
t = time.perf_counter(); transitions, manifest = load_dataset(sys.argv[1]); load = time.perf_counter() - t
after_load = rss()
t = time.perf_counter(); buffer = make_data_buffer(transitions.numel(), 256); buffer.extend(transitions); fill = time.perf_counter() - t
batch = buffer.sample()
touched = float(transitions["observation"].sum())  # the memmap's pages are resident once read
print(json.dumps({"load_s": load, "fill_s": fill, "rss_base_mib": base, "rss_after_load_mib": after_load,
                  "rss_after_fill_mib": rss(), "bytes": sum(f["bytes"] for f in manifest["files"].values())}))
"""


def synthetic(n: int, obs: int, act: int) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": torch.randn(n, obs, generator=g),
            "action": torch.rand(n, act, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(n, obs, generator=g),
                "reward": torch.randn(n, 1, generator=g),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
                "truncated": torch.zeros(n, 1, dtype=torch.bool),
                "done": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=500_000)
    parser.add_argument("--dir", type=Path, default=Path("/tmp/qtopt-bench-datasets"))
    args = parser.parse_args()
    shutil.rmtree(args.dir, ignore_errors=True)
    results = {}
    for name, (obs, act) in SIZES.items():
        path = args.dir / name
        save_dataset(synthetic(args.transitions, obs, act), path, env_id=f"{name}-synthetic")
        out = subprocess.run([sys.executable, "-c", PROBE, str(path), str(Path(__file__).resolve().parents[1])],
                             capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        results[name] = r
        print(f"{name} ({args.transitions} transitions, {r['bytes'] / 2**20:.0f} MiB on disk): load+verify "
              f"{r['load_s']:.2f} s, fill buffer {r['fill_s']:.2f} s; RSS {r['rss_base_mib']:.0f} -> "
              f"{r['rss_after_load_mib']:.0f} -> {r['rss_after_fill_mib']:.0f} MiB")
    shutil.rmtree(args.dir, ignore_errors=True)
    hc = results["halfcheetah"]
    over = (hc["rss_after_fill_mib"] - hc["rss_base_mib"]) / (hc["bytes"] / 2**20)
    print(f"reacher_load_s={results['reacher']['load_s']:.2f} halfcheetah_load_s={hc['load_s']:.2f} rss_over_raw={over:.2f}")


if __name__ == "__main__":
    main()
