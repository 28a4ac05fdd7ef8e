"""Every config option composes and builds; inconsistent values stop with one line naming the key."""
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict

from qtopt_torchrl.config import validate
from qtopt_torchrl.errors import ConfigError

CONF = Path(__file__).resolve().parents[1] / "conf"
GROUPS = ["env", "agent", "loss", "replay", "exploration", "data"]


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


SCHEDULE = ("gamma", "optim.lr", "target.tau", "training.updates_per_rollout", "data.warmup_frames")


def _schedule(cfg):
    return tuple(OmegaConf.select(cfg, key) for key in SCHEDULE)


def test_default_is_qtopt_with_the_tuned_schedule_on_reacher():
    cfg = _compose()
    assert cfg.env.id == "ReacherBulletEnv-v0" and cfg.agent.name == "qtopt" and cfg.variant_name == "tuned"
    assert cfg.total_frames == 300_000 and cfg.seed == 133156
    assert (cfg.cem.num_samples, cfg.cem.num_elites, cfg.cem.num_iterations, cfg.cem.init_std) == (64, 6, 3, 0.1)
    assert (cfg.stabilizers.target_noise, cfg.stabilizers.target_noise_clip, cfg.stabilizers.twin) == (0.2, 0.5, False)
    for agent in ("q2r_opt", "q2f_opt"):  # the distributional losses do not smooth: the tuned recipe leaves it off
        assert _compose(f"agent={agent}").stabilizers.target_noise == 0.0
    assert cfg.exploration.epsilon == 0.02 and cfg.replay.name == "uniform" and cfg.loss.name == "huber"
    assert _schedule(cfg) == (0.98, 7.3e-4, 0.02, 150, 10000)
    validate(cfg)


@pytest.mark.parametrize("variant", ["vanilla", "pal", "per", "noisy", "per_noisy"])
def test_paper_variants_train_with_the_paper_schedule(variant):
    assert _schedule(_compose(f"variant={variant}")) == (0.9, 3.0e-4, 0.005, 32, 1500)
    assert _compose(f"variant={variant}").stabilizers.target_noise == 0.0  # the paper's target: no smoothing
    # the command line still wins: a paper variant on the tuned schedule, and one key of it changed
    assert _schedule(_compose(f"variant={variant}", "recipe=tuned", "gamma=0.95")) == (0.95, 7.3e-4, 0.02, 150, 10000)


@pytest.mark.parametrize("recipe", ["paper", "tuned"])
def test_mixed_and_offline_data_keep_no_warmup_under_either_recipe(recipe):
    for mode in ("mixed", "offline"):
        assert _compose(f"recipe={recipe}", f"data={mode}").data.warmup_frames == 0


@pytest.mark.parametrize(
    "override", [f"{g}={p.stem}" for g in GROUPS for p in sorted((CONF / g).glob("*.yaml"))]
)
def test_every_group_option_composes_and_validates(override):
    extra = ["data.offline_path=/datasets/reacher"] if override in ("data=mixed", "data=offline") else []
    validate(_compose(override, *extra))


@pytest.mark.parametrize("mode", ["mixed", "offline"])
def test_mixed_and_offline_need_a_dataset(mode):
    with pytest.raises(ConfigError, match=f"data={mode} needs a dataset: pass data.offline_path="):
        validate(_compose(f"data={mode}"))


def test_every_env_option_builds_its_env():
    from qtopt_torchrl.envs import env_dims, make_env

    for path in sorted((CONF / "env").glob("*.yaml")):
        cfg = _compose(f"env={path.stem}")
        env = make_env(cfg.env.id, seed=0, max_episode_steps=cfg.env.max_episode_steps)
        assert min(env_dims(env)) >= 1
        env.close()


@pytest.mark.parametrize(
    "override, key",
    [
        ("cem.num_elites=100", "cem.num_elites"),
        ("batch_size=-4", "batch_size"),
        ("cem.num_samples=0", "cem.num_samples"),
        ("target.tau=0", "target.tau"),
        ("exploration.epsilon=1.5", "exploration.epsilon"),
        ("loss.name=l1", "loss.name"),
        ("training.gpb=7", "training.updates_per_rollout"),
        ("precision.cem=fp16", "precision.cem"),
        ("precision.compile=maybe", "precision.compile"),
        ("precision.fused=yes", "precision.fused"),
        ("agent.hidden_sizes=[256,0]", "agent.hidden_sizes"),
        ("agent=q2f_opt agent.embedding_layer=middle", "agent.embedding_layer"),
        ("agent=q2f_opt agent.embedding_layer=first agent.hidden_sizes=[64]", "agent.embedding_layer"),
        ("data=mixed data.offline_path=/x data.online_fraction.end=2", "data.online_fraction.end"),
        ("cem.start=top", "cem.start='top' is not one of centre, proposal"),
        ("cem.start=proposal", "cem.start=proposal starts the acting CEM at the target search's learned proposal, and "
                               "search.kind=cem has none: set search.kind=proposal"),
        ("recipe=lean cem.start=proposal", "search.kind=memory has none"),
        ("search.kind=beam", "search.kind='beam' is not one of cem, memory, proposal"),
        ("recipe=lean_proposal search.proposal_lr=0", "search.proposal_lr=0 must be a finite number > 0"),
        ("recipe=lean_proposal search.proposal_hidden=[256,0]", "search.proposal_hidden=[256, 0] must be positive"),
        ("recipe=lean_proposal search.proposal_hidden=[]", "search.proposal_hidden=[] must be positive"),
        ("recipe=lean_proposal distributed=ray", "search.kind=proposal"),
    ],
)
def test_inconsistent_values_name_the_key(override, key):
    cfg = _compose(*override.split())
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    assert key in str(err.value) and "\n" not in str(err.value)


def test_every_field_has_a_comment():
    # The config is the user's manual: every key of config.yaml and of the group files is commented
    # (section headers and Hydra's own block excepted).
    for path in [CONF / "config.yaml", *sorted(CONF.glob("*/*.yaml"))]:
        for line in path.read_text().split("\nhydra:")[0].splitlines():
            stripped = line.strip()
            if not stripped or stripped.startswith(("#", "-")) or stripped.endswith(":"):
                continue
            assert "#" in line, f"{path.relative_to(CONF)}: {line!r} has no comment"
            # YAML reads a '#' glued to a value as part of the value.
            assert " #" in line, f"{path.relative_to(CONF)}: {line!r}: the comment is glued to the value"


@pytest.mark.parametrize("overrides, name", [
    ([], "reacher-qtopt"),
    (["replay=per"], "reacher-qtopt-per"),
    (["replay=per", "replay.prioritize=both"], "reacher-qtopt-per_both"),
    (["variant=per_noisy", "data=mixed"], "reacher-qtopt-per_noisy-mixed"),
    (["exploration=noisy", "loss=pal", "data=offline"], "reacher-qtopt-noisy-pal-offline"),
    (["distributed=ray"], "reacher-qtopt-ray"),
    (["variant=vanilla"], "reacher-qtopt-vanilla"),
    (["variant=fig6_q2r_per_noisy_mixed"], "reacher-q2r_opt-q2r_per_noisy_mixed"),
    (["env=hopper", "variant=pal"], "hopper-qtopt-pal"),
])
def test_run_folders_say_what_they_hold(overrides, name):
    from hydra.core.hydra_config import HydraConfig

    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides, return_hydra_config=True)
        HydraConfig.instance().set_config(cfg)
        folder, run = cfg.hydra.run.dir.split("/")[1:]
    assert folder == name and run.startswith("seed133156-")


def test_frames_scale_without_an_experiment_is_refused():
    with pytest.raises(ConfigError, match=r"frames_scale=0.1 scales an experiment's budget .*total_frames=30000"):
        validate(_compose("frames_scale=0.1"))
    validate(_compose("experiment=fig5_pal", "frames_scale=0.1"))


def test_help_shows_the_configs_comments():
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, str(CONF.parent / "run.py"), "--help"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "variant: fig6_q2f_per_noisy_mixed" in proc.stdout  # the groups and their options
    assert "seed: 133156                # seeds Python, NumPy, torch and the envs" in proc.stdout  # with its comment
    assert "hydra:" not in proc.stdout
    proc = subprocess.run([sys.executable, str(CONF.parent / "run.py"), "-m", "experiment=fig5_pal", "--cfg", "job"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    assert "experiment_name: fig5_pal" in proc.stdout and "hydra.sweeper.params" in proc.stderr


# Bad values through the real entry point: (override, key the one line must name). Each is refused by
# run.py before anything is built or written: one line, exit 2, no traceback, no run folder.
BAD_VALUES = [
    ("device=foo", "device"),
    ("device=cuda:x", "device"),
    ("seed=abc", "seed"),
    ("seed=-1", "seed"),
    ("seed=1.5", "seed"),
    ("threads=abc", "threads"),
    ("threads=0", "threads"),
    ("optim.lr=abc", "optim.lr"),
    ("optim.lr=inf", "optim.lr"),
    ("optim.lr=nan", "optim.lr"),
    ("optim.lr=-1", "optim.lr"),
    ("optim.max_grad_norm=abc", "optim.max_grad_norm"),
    ("gamma=abc", "gamma"),
    ("gamma=1.5", "gamma"),
    ("gamma=nan", "gamma"),
    ("total_frames=0", "total_frames"),
    ("total_frames=1e5", "total_frames"),
    ("batch_size=abc", "batch_size"),
    ("data.rollout_frames=-5", "data.rollout_frames"),
    ("data.warmup_frames=abc", "data.warmup_frames"),
    ("data.save_dataset=maybe", "data.save_dataset"),
    ("cem.init_std=inf", "cem.init_std"),
    ("cem.std_floor=0", "cem.std_floor"),
    ("cem.num_iterations=0", "cem.num_iterations"),
    ("collector.num_envs=0", "collector.num_envs"),
    ("collector.kind=threads", "collector.kind"),
    ("target.tau=abc", "target.tau"),
    ("target.lag=0", "target.lag"),
    ("exploration.epsilon=nan", "exploration.epsilon"),
    ("eval.episodes=0", "eval.episodes"),
    ("eval.final_episodes=-1", "eval.final_episodes"),
    ("eval.interval_frames=abc", "eval.interval_frames"),
    ("checkpoint.interval_frames=0", "checkpoint.interval_frames"),
    ("checkpoint.interval_minutes=0", "checkpoint.interval_minutes"),
    ("logging.progress=maybe", "logging.progress"),
    ("logging.tensorboard=1", "logging.tensorboard"),
    ("env.max_episode_steps=0", "env.max_episode_steps"),
    ("env.id=NoSuchEnv-v0", "env.id"),
    ("agent.hidden_sizes=abc", "agent.hidden_sizes"),
    ("frames_scale=2", "frames_scale"),
    ("replay.capacity=abc", "replay.capacity"),
    ("training.buffer_size=abc", "training.buffer_size"),
    ("training.updates_per_rollout=0", "training.updates_per_rollout"),
    ("precision.fused=1", "precision.fused"),
    ("loss=pal loss.alpha=-1", "loss.alpha"),
    ("loss.kappa=inf", "loss.kappa"),
    ("replay=per replay.alpha=abc", "replay.alpha"),
    ("replay=per replay.eps=0", "replay.eps"),
    ("exploration=noisy exploration.sigma_init=nan", "exploration.sigma_init"),
    ("agent=q2r_opt agent.num_quantiles=abc", "agent.num_quantiles"),
    ("agent=q2f_opt agent.risk_eta=inf", "agent.risk_eta"),
    ("data=mixed data.offline_path=/nonexistent/ds", "data.offline_path: dataset /nonexistent/ds does not exist"),
    ("data=mixed data.offline_path=x data.online_fraction.start=abc", "data.online_fraction.start"),
    ("progress=false", "progress: no such config key; did you mean logging.progress?"),
    ("cem.num_sample=3", "cem.num_sample: no such config key; did you mean cem.num_samples?"),
    ("agent=q3_opt", "agent=q3_opt: no such option; choose one of q2f_opt, q2r_opt, qtopt"),
    ("threads=-1", "threads"),
    ("cem.std_floor=10", "cem.std_floor"),
    ("cem.std_floor=0.5", "cem.std_floor=0.5 must be below cem.init_std=0.1"),
    ("cem.init_std=1e30", "cem.init_std"),
    ("stabilizers.n_step=0", "stabilizers.n_step=0 must be an integer >= 1"),  # (under recipe=tuned's interpolation)
    ("search.local_std=5", "search.local_std=5 must be a finite number in (0.0, 2.0]"),
    ("env.id=CarRacing-v3", 'pip install "gymnasium[box2d]"'),
    ("replay.capacity=1000000000000", "replay.capacity=1000000000000: the data buffers would take about"),
    ("data.save_dataset=true data.dataset_path=/proc/nope/ds", "data.dataset_path: /proc/nope/ds cannot be written"),
]


def test_override_keys_are_checked_against_every_config_file():
    """Keys of config.yaml, of any group option (under the group, or at the top for _global_ files) and
    Hydra's own pass; a typo or an unknown option is one ConfigError naming it."""
    from qtopt_torchrl.cli import check_override_keys

    good = ["run.py", "agent=q2f_opt", "agent.num_quantiles=8", "data.online_fraction.start=0.5", "loss.alpha=0.5",
            "distributed.collectors=2", "stabilizers.twin=true", "env.max_episode_steps=100", "experiment=fig5_pal",
            "hydra.run.dir=x", "hydra/launcher=joblib", "+new_key=1", "~logging", "-m", "variant=pal,per", "--cfg", "job"]
    check_override_keys(good, CONF)
    for arg, message in [("tau=0.1", "did you mean target.tau?"), ("optim.learning_rate=1", "no such config key"),
                         ("env=mars", "env=mars: no such option"), ("variant=pal,nope", "variant=nope: no such option")]:
        with pytest.raises(ConfigError, match=message):
            check_override_keys(["run.py", "-m", arg], CONF)


# Rows of BAD_VALUES that ``validate`` refuses (the rest are the command line's key check, the env's or the run dir's).
VALIDATED = [(o, k) for o, k in BAD_VALUES if not o.startswith(("env.id=", "data=mixed data.offline_path=/", "progress=",
                                                                "cem.num_sample=", "agent=q3", "replay.capacity=1",
                                                                "data.save_dataset=true data.dataset_path="))]


def test_a_bad_value_is_refused_before_torch_loads():
    """A typo'd value costs a second, not the torch import (several seconds; ~14 s beside two runs): ``validate``
    checks what needs no registry first. Run in a fresh interpreter, where nothing has imported torch yet."""
    import json
    import subprocess
    import sys

    script = f"""
import json, sys
from hydra import compose, initialize_config_dir
from qtopt_torchrl.config import validate
from qtopt_torchrl.errors import ConfigError
refused = {{}}
with initialize_config_dir(config_dir={str(CONF)!r}, version_base="1.3"):
    for override in {[o for o, _ in VALIDATED]!r}:
        try:
            validate(compose(config_name="config", overrides=override.split()))
            refused[override] = None
        except ConfigError as err:
            refused[override] = str(err)
print(json.dumps({{"refused": refused, "torch": "torch" in sys.modules}}))
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    wrong = {o: out["refused"][o] for o, key in VALIDATED if out["refused"][o] is None or key not in out["refused"][o]}
    assert not wrong, wrong
    assert not out["torch"], "validate imported torch to refuse a bad value"


def _bad_value_lines(tmp_path, table):
    """Run every row of ``table`` through run.py (three at a time); returns ``{override: (proc, dir)}``."""
    import os
    import subprocess
    import sys
    from concurrent.futures import ThreadPoolExecutor

    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}

    def run(row):
        override, _ = row
        run_dir = tmp_path / f"run{table.index(row)}"
        cmd = [sys.executable, str(CONF.parent / "run.py"), f"hydra.run.dir={run_dir}", "logging.progress=false",
               *override.split()]
        return override, (subprocess.run(cmd, capture_output=True, text=True, cwd="/", env=env, timeout=300), run_dir)

    with ThreadPoolExecutor(3) as pool:
        return dict(pool.map(run, table))


def test_every_bad_value_gets_one_line_through_run_py(tmp_path):
    import torch

    table = BAD_VALUES + ([] if torch.cuda.is_available() else [("device=cuda", "device")])
    results = _bad_value_lines(tmp_path, table)
    problems = []
    for override, key in table:
        proc, run_dir = results[override]
        lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
        ok = (proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and key in lines[0]
              and "Traceback" not in proc.stderr and not run_dir.exists())
        if not ok:
            problems.append(f"{override}: rc {proc.returncode}, dir left {run_dir.exists()}, stderr {proc.stderr[-600:]!r}")
    assert not problems, "\n".join(problems)


def test_keys_added_since_a_run_started_do_not_block_its_resume_or_its_sweep():
    """A run's config.yaml predates keys the library added later (their defaults keep its behaviour)."""
    from qtopt_torchrl.config import config_differences
    from qtopt_torchrl.sweeps import IGNORED_KEYS

    old = {"seed": 1, "optim": {"lr": 0.1}, "threads": 1, "total_frames": 10}
    new = {"seed": 1, "optim": {"lr": 0.1, "new_key": 3}, "stabilizers": {"twin": False}, "threads": 1,
           "total_frames": 10}
    assert config_differences(new, old) == [] and config_differences(new, old, IGNORED_KEYS) == []
    changed = {"seed": 2, "optim": {}, "threads": 2, "total_frames": 20}
    assert list(map(str, config_differences(changed, old))) == ["optim.lr=<absent> (the run: 0.1)", "seed=2 (the run: 1)"]
    # a sweep's rerun may change less than a resume: the budget is part of what a job computes
    assert [d.key for d in config_differences(changed, old, IGNORED_KEYS)] == ["optim.lr", "seed", "total_frames"]


def test_tuning_recipe_searches_schema_keys_with_optunas_sweeper():
    # conf/tune/lean.yaml: each searched key is a key of the config with a checked range, and a value at either
    # end of its interval is a valid run.
    from hydra.core.override_parser.overrides_parser import OverridesParser

    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["tune=lean"], return_hydra_config=True)
    assert "OptunaSweeper" in cfg.hydra.sweeper._target_ and cfg.hydra.sweeper.direction == "maximize"
    assert cfg.search.kind == "memory"  # the lean recipe's knobs
    parser = OverridesParser.create()
    for key, spec in cfg.hydra.sweeper.params.items():
        assert _rules_of(key) in (["SCHEMA"], ["dataclass"]), key
        bounds = parser.parse_override(f"{key}={spec}").value()  # an interval or a range sweep
        ends = (bounds.start, bounds.stop - 1) if hasattr(bounds, "stop") else (bounds.start, bounds.end)
        for end in ends:
            validate(_compose("recipe=lean", f"{key}={end}"))


def _conf_keys() -> dict[str, list[str]]:
    """Every leaf key conf/ writes, with the files that write it: config.yaml's, and each group option's under its
    group (at the top for ``# @package _global_`` files); Hydra's own blocks and the defaults lists left out."""
    import yaml

    keys: dict[str, list[str]] = {}

    def walk(node, prefix, path):
        for key, value in node.items():
            if key in ("defaults", "hydra") and not prefix:
                continue
            if isinstance(value, dict) and value:
                walk(value, f"{prefix}{key}.", path)
            else:
                keys.setdefault(f"{prefix}{key}", []).append(str(path.relative_to(CONF)))

    for path in [CONF / "config.yaml", *sorted(CONF.glob("*/*.yaml"))]:
        text = path.read_text()
        top = path.parent == CONF or "# @package _global_" in text.splitlines()[:3]
        walk(yaml.safe_load(text) or {}, "" if top else f"{path.parent.name}.", path)
    return keys


def _rules_of(key: str) -> list[str]:
    """Which of the config's statements state ``key``: a SCHEMA entry, a field of its block's dataclass, or
    CHECKED_ELSEWHERE (as a key or a key under one)."""
    from dataclasses import fields

    from qtopt_torchrl.config import CHECKED_ELSEWHERE, SCHEMA
    from qtopt_torchrl.settings import BLOCKS

    block, _, name = key.partition(".")
    return ([] + (["SCHEMA"] if key in SCHEMA else [])
            + (["dataclass"] if block in BLOCKS and name in {f.name for f in fields(BLOCKS[block])} else [])
            + (["CHECKED_ELSEWHERE"] if any(key == k or key.startswith(k + ".") for k in CHECKED_ELSEWHERE) else []))


def test_every_key_of_conf_is_stated_once():
    """Each key of conf/ has one rule: a SCHEMA entry (config.py), a field of its block's dataclass (settings.py:
    cem, search, stabilizers), or an entry of CHECKED_ELSEWHERE; and each of those states a key conf/ writes. A
    key added in one place only fails here."""
    from dataclasses import fields

    from qtopt_torchrl.config import CHECKED_ELSEWHERE, SCHEMA
    from qtopt_torchrl.settings import BLOCKS

    keys = _conf_keys()
    wrong = {key: (_rules_of(key), files) for key, files in keys.items() if len(_rules_of(key)) != 1}
    assert not wrong, f"keys of conf/ without exactly one rule (rules, files): {wrong}"
    stale = [k for k in SCHEMA if k not in keys] + [k for k in CHECKED_ELSEWHERE
                                                   if not any(key == k or key.startswith(k + ".") for key in keys)]
    assert not stale, f"rules for keys no file of conf/ writes: {stale}"
    assert not [k for k in SCHEMA if k.split(".")[0] in BLOCKS], "a block with a dataclass is checked by it alone"
    for block, cls in BLOCKS.items():  # config.yaml, the manual, writes every setting of the blocks
        unwritten = [f.name for f in fields(cls) if "config.yaml" not in keys.get(f"{block}.{f.name}", [])]
        assert not unwritten, f"conf/config.yaml does not write {block}.{unwritten}"


# Where the default run (recipe=tuned: conf/recipe/tuned_v1.yaml) differs from the blocks' dataclass defaults, which
# are QT-Opt's (a config that predates a key gets its default): each on purpose, with its reason.
DEFAULT_RUN_DIFFERS = {
    "cem.num_iterations": (3, "tuned_v1's narrow CEM: the paper's 2 rounds reach no further from std 0.1 (learning.md 7e)"),
    "cem.init_std": (0.1, "tuned_v1's narrow CEM: it starts around the box's centre (docs/learning.md 7e)"),
    "stabilizers.target_noise": (0.2, "TD3's target smoothing, on in the tuned recipe (docs/learning.md 7h)"),
}


def test_the_blocks_defaults_are_written_once():
    """conf/config.yaml writes each block's dataclass defaults as they are; the default run differs from them only
    where DEFAULT_RUN_DIFFERS says why."""
    import yaml
    from dataclasses import fields

    from qtopt_torchrl.settings import BLOCKS

    written = yaml.safe_load((CONF / "config.yaml").read_text())
    cfg = OmegaConf.to_container(_compose(), resolve=True)
    differs = {}
    for block, cls in BLOCKS.items():
        defaults = {f.name: list(f.default) if isinstance(f.default, tuple) else f.default for f in fields(cls)}
        assert written[block] == defaults, block
        differs |= {f"{block}.{k}": v for k, v in cfg[block].items() if v != defaults[k]}
    assert differs == {k: value for k, (value, _) in DEFAULT_RUN_DIFFERS.items()}
