"""The paper's figures keep the paper's QT-Opt: every job of every ``conf/experiment/*`` sweep, and every paper
variant run on its own (``variant=vanilla`` and the rest), resolves to the config recorded in
``tests/data/figure_configs.json`` before issue 20 changed the defaults. A new default that leaks into a figure
(or a finished figure job that would no longer be skipped, since a sweep skips a job only when its saved config
matches) fails here, naming the job and the keys.

After a deliberate change to a figure's config, rewrite the record: ``python tests/test_figure_configs.py --write``.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import pytest

CONF = Path(__file__).resolve().parents[1] / "conf"
RECORD = Path(__file__).resolve().parent / "data" / "figure_configs.json"
ABSENT = "<absent>"  # a key the base config has and a job's config does not
# Keys added to conf/ after the record, with the value that keeps the recorded behaviour (a sweep's rerun, too,
# lets a finished job's config lack a key: config.config_differences). A new key is listed here or fails.
ADDED = {
    "diagnose.interval_frames": None, "diagnose.states": 10, "diagnose.actions": 5, "diagnose.episodes": 2,
    "diagnose.tolerance": 0.001, "optim.lr_final": None,
    "cem.refit": "clipped", "cem.output": "best", "search.kind": "cem", "search.local_samples": 8, "search.local_std": 0.1,
    "search.uniform_samples": 4, "search.start": "uniform",
    "cem.start": "centre", "search.proposal_hidden": [256, 256], "search.proposal_lr": 0.001,
    "logging.backend": "tensorboard", "logging.project": "qtopt-torchrl", "eval.objective": "final",
}


def resolved_configs() -> dict[str, dict[str, object]]:
    """Each figure job's resolved config (flat keys; the seed axis left out, it only sets ``seed``), by
    ``<experiment>: <the job's swept overrides>``, and each paper variant's own run by ``run: variant=<name>``."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from qtopt_torchrl.config import _flatten  # (and its resolvers; the flattening a sweep's rerun compares)
    import qtopt_torchrl.sweeps  # noqa: F401

    jobs: dict[str, list[str]] = {}
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        for experiment in sorted(p.stem for p in (CONF / "experiment").glob("*.yaml")):
            cfg = compose(config_name="config", overrides=[f"experiment={experiment}"], return_hydra_config=True)
            params = {k: str(v).split(",") for k, v in cfg.hydra.sweeper.params.items() if k != "seed"}
            keys = sorted(params)
            for values in itertools.product(*(params[k] for k in keys)):
                swept = [f"{k}={v}" for k, v in zip(keys, values)]
                jobs[f"{experiment}: {','.join(swept)}"] = [f"experiment={experiment}", *swept]
        for variant in sorted(p.stem for p in (CONF / "variant").glob("*.yaml") if p.stem in PAPER_VARIANTS):
            jobs[f"run: variant={variant}"] = [f"variant={variant}"]
        return {name: _flatten(OmegaConf.to_container(compose(config_name="config", overrides=overrides), resolve=True))
                for name, overrides in jobs.items()}


# the variants the paper's figures compare (conf/variant/*.yaml but the project's own default)
PAPER_VARIANTS = ("vanilla", "pal", "per", "noisy", "per_noisy", "fig6_q2f_per_noisy_mixed",
                  "fig6_q2r_per_noisy_mixed", "fig6_vanilla_mixed")


def _record(configs: dict[str, dict]) -> dict:
    """Compact: the first job's config whole, every job as its differences from it."""
    base = next(iter(configs.values()))
    jobs = {}
    for name, flat in configs.items():
        diff = {k: v for k, v in flat.items() if base.get(k, ABSENT) != v}
        diff.update({k: ABSENT for k in base if k not in flat})
        jobs[name] = diff
    return {"base": base, "jobs": jobs}


def _expand(record: dict) -> dict[str, dict]:
    out = {}
    for name, diff in record["jobs"].items():
        flat = {**record["base"], **diff}
        out[name] = {k: v for k, v in flat.items() if v != ABSENT}
    return out


@pytest.fixture(scope="module")
def current():
    return resolved_configs()


def test_every_figure_job_and_paper_variant_is_recorded(current):
    recorded = _expand(json.loads(RECORD.read_text()))
    assert sorted(current) == sorted(recorded), "jobs added or removed: rewrite the record (see the docstring)"
    assert len([name for name in current if name.startswith("fig5_pal:")]) == 6  # 3 variants x 2 data modes


def test_figure_configs_are_unchanged(current):
    recorded = _expand(json.loads(RECORD.read_text()))
    changed = {}
    for name, flat in current.items():
        old = {**ADDED, **recorded.get(name, {})}
        keys = sorted(k for k in set(flat) | set(old) if flat.get(k, ABSENT) != old.get(k, ABSENT))
        if keys:
            changed[name] = {k: (old.get(k, ABSENT), flat.get(k, ABSENT)) for k in keys}
    assert not changed, "figure configs changed (key: (recorded, now)):\n" + "\n".join(
        f"  {name}: {diff}" for name, diff in list(changed.items())[:8])


if __name__ == "__main__" and "--write" in sys.argv:
    RECORD.parent.mkdir(exist_ok=True)
    RECORD.write_text(json.dumps(_record(resolved_configs()), indent=1, sort_keys=True) + "\n")
    print(f"wrote {RECORD}")
