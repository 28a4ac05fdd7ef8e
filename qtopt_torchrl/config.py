"""Checks of a composed config, run before anything is built: one line per problem, naming the key."""
from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from qtopt_torchrl.errors import ConfigError


def scale_frames(frames, scale) -> int:
    """``${scale_frames:F,S}``: a frame budget ``F`` scaled by ``S`` (experiments' ``frames_scale``)."""
    return max(1, int(round(float(frames) * float(scale))))


if not OmegaConf.has_resolver("scale_frames"):
    OmegaConf.register_new_resolver("scale_frames", scale_frames)
if not OmegaConf.has_resolver("job_dir"):  # (conf/config.yaml: hydra.sweep, the stable job directories)
    from qtopt_torchrl.sweeps import job_dirname, sweep_name

    OmegaConf.register_new_resolver("job_dir", job_dirname)
    OmegaConf.register_new_resolver("sweep_name", sweep_name)


def run_name(env, agent, variant, replay, prioritize, exploration, loss, data, distributed) -> str:
    """``${run_name:...}`` (``hydra.run.dir``): a run folder that says what it holds, e.g.
    ``reacher-qtopt-per-noisy-mixed-ray``: the env, the agent, then the variant and every choice that
    differs from vanilla QT-Opt that the variant's name does not already say."""
    words = [str(env), str(agent)]
    if variant and variant != "vanilla":
        words.append(str(variant))
    said = set(str(variant or "").split("_"))
    extras = [
        ("per" if prioritize in (None, "data") else f"per_{prioritize}") if replay == "per" else None,
        "noisy" if exploration == "noisy" else None,
        str(loss) if loss not in ("huber", None) else None,
        str(data) if data not in ("online", None) else None,
        str(distributed) if distributed not in ("none", None) else None,
    ]
    words += [w for w in extras if w and not set(w.split("_")) <= said]
    return "-".join(words)


if not OmegaConf.has_resolver("run_name"):
    OmegaConf.register_new_resolver("run_name", run_name)


def config_help() -> str:
    """``${config_help:}`` (``run.py --help``): ``conf/config.yaml`` as written, with its comments, up to
    its ``hydra:`` block; Hydra's own ``$CONFIG`` would print the values without them."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "conf" / "config.yaml").read_text()
    return text.split("\nhydra:", 1)[0].rstrip()


if not OmegaConf.has_resolver("config_help"):
    OmegaConf.register_new_resolver("config_help", config_help)

CHOICES = {
    "agent.critic": ("mlp", "qr", "iqn"),
    "loss.name": ("huber", "mse", "pal"),
    "replay.name": ("uniform", "per"),
    "exploration.name": ("epsilon", "noisy"),
    "data.mode": ("online", "mixed", "offline"),
    "precision.cem": ("auto", "fp32", "bf16"),
}


def _get(cfg: DictConfig, dotted: str):
    node = cfg
    for part in dotted.split("."):
        node = node[part]
    return node


def validate(cfg: DictConfig) -> None:
    """Raise ``ConfigError`` naming the first inconsistent key of ``cfg``."""
    for key, allowed in CHOICES.items():
        value = _get(cfg, key)
        if value not in allowed:
            raise ConfigError(f"{key}={value!r} is not one of {', '.join(allowed)}")

    def positive(key: str, allow_zero: bool = False):
        value = _get(cfg, key)
        ok = isinstance(value, int) and not isinstance(value, bool) and (value >= 0 if allow_zero else value > 0)
        if not ok:
            raise ConfigError(f"{key}={value!r} must be an integer {'>= 0' if allow_zero else '> 0'}")

    for key in (
        "total_frames", "batch_size", "cem.num_samples", "cem.num_elites", "cem.num_iterations",
        "target.lag", "training.gpb", "training.updates_per_rollout", "replay.capacity",
        "eval.interval_frames", "eval.episodes", "checkpoint.interval_frames",
    ):
        positive(key)
    positive("data.warmup_frames", allow_zero=True)
    if not 0 < float(cfg.frames_scale) <= 1:
        raise ConfigError(f"frames_scale={cfg.frames_scale} must be in (0, 1]")
    if float(cfg.frames_scale) != 1 and not cfg.get("experiment_name"):
        # only an experiment's budget is frames_scale x the paper's: elsewhere it would be silently ignored
        raise ConfigError(
            f"frames_scale={cfg.frames_scale} scales an experiment's budget (python run.py -m experiment=fig5_pal "
            f"frames_scale={cfg.frames_scale}); for one run set total_frames instead (total_frames="
            f"{scale_frames(cfg.total_frames, cfg.frames_scale)})"
        )
    positive("eval.final_episodes", allow_zero=True)
    if "collector" in cfg:
        positive("collector.num_envs")
        if cfg.collector.kind not in ("vector", "serial", "parallel"):
            raise ConfigError(f"collector.kind={cfg.collector.kind!r} is not one of vector, serial, parallel")
        if cfg.collector.num_envs > 1 and OmegaConf.select(cfg, "distributed.name", default="none") != "none":
            raise ConfigError("collector.num_envs > 1 is for the single-process loop: with distributed=ray "
                              "scale out with distributed.collectors")
    for key, default in (("compile", False), ("fused", True)):
        if not isinstance(cfg.precision.get(key, default), bool):
            raise ConfigError(f"precision.{key}={cfg.precision[key]!r} must be true or false")
    if cfg.cem.num_elites > cfg.cem.num_samples:
        raise ConfigError(
            f"cem.num_elites ({cfg.cem.num_elites}) must be <= cem.num_samples ({cfg.cem.num_samples})"
        )
    if not all(isinstance(h, int) and h > 0 for h in cfg.agent.hidden_sizes) or not cfg.agent.hidden_sizes:
        raise ConfigError(f"agent.hidden_sizes={list(cfg.agent.hidden_sizes)} must be positive integers")
    if cfg.training.buffer_size is not None:
        positive("training.buffer_size")
        if cfg.training.buffer_size < cfg.batch_size:
            raise ConfigError(
                f"training.buffer_size ({cfg.training.buffer_size}) must be >= batch_size ({cfg.batch_size})"
            )
    if cfg.training.updates_per_rollout % cfg.training.gpb:
        raise ConfigError(
            f"training.updates_per_rollout ({cfg.training.updates_per_rollout}) must be a multiple of "
            f"training.gpb ({cfg.training.gpb})"
        )
    if cfg.replay.capacity < cfg.batch_size:
        raise ConfigError(f"replay.capacity ({cfg.replay.capacity}) must be >= batch_size ({cfg.batch_size})")
    ranges = {
        "gamma": (0.0, 1.0, True),
        "target.tau": (0.0, 1.0, False),
        "exploration.epsilon": (0.0, 1.0, True),
    }
    for key, (lo, hi, lo_ok) in ranges.items():
        value = float(_get(cfg, key))
        if not ((lo <= value if lo_ok else lo < value) and value <= hi):
            raise ConfigError(f"{key}={value} must be in {'[' if lo_ok else '('}{lo}, {hi}]")
    for key in ("optim.lr", "cem.init_std", "cem.std_floor"):
        if not float(_get(cfg, key)) > 0:
            raise ConfigError(f"{key}={_get(cfg, key)} must be > 0")
    if cfg.optim.max_grad_norm is not None and not float(cfg.optim.max_grad_norm) > 0:
        raise ConfigError(f"optim.max_grad_norm={cfg.optim.max_grad_norm} must be > 0 or null")
    if cfg.env.max_episode_steps is not None:
        positive("env.max_episode_steps")
    _validate_extensions(cfg)
    from qtopt_torchrl.objectives.stabilized import Stabilizers

    Stabilizers.of(cfg)
    _validate_data(cfg)
    _validate_distributional(cfg)
    _validate_distributed(cfg)


def _validate_distributional(cfg: DictConfig) -> None:
    """Q2R-Opt and Q2F-Opt: quantile counts, risk distortion, and the element losses they support."""
    from qtopt_torchrl.modules.risk import check_risk

    if cfg.agent.critic == "mlp":
        return
    if cfg.loss.name == "mse":
        raise ConfigError(f"loss=mse has no quantile form for agent={cfg.agent.name}: use loss=huber or loss=pal")
    keys = ["num_quantiles"] if cfg.agent.critic == "qr" else ["num_cosines", "num_taus", "num_target_taus", "num_scoring_taus"]
    for key in keys:
        value = cfg.agent[key]
        if not (isinstance(value, int) and value > 0):
            raise ConfigError(f"agent.{key}={value!r} must be an integer > 0")
    if cfg.agent.critic == "iqn":
        layer = cfg.agent.get("embedding_layer", "last")
        if layer not in ("first", "last"):
            raise ConfigError(f"agent.embedding_layer={layer!r} is not one of first, last")
        if layer == "first" and len(cfg.agent.hidden_sizes) < 2:
            raise ConfigError("agent.embedding_layer=first needs agent.hidden_sizes with at least 2 layers")
    try:
        check_risk(cfg.agent.risk, float(cfg.agent.risk_eta))
    except ValueError as err:
        raise ConfigError(str(err)) from None


def _validate_data(cfg: DictConfig) -> None:
    """The data modes: online, mixed (offline dataset + online), offline."""
    mode = cfg.data.mode
    if mode in ("mixed", "offline"):
        if OmegaConf.is_missing(cfg.data, "offline_path") or not cfg.data.offline_path:
            raise ConfigError(
                f"data={mode} needs a dataset: pass data.offline_path=<dataset dir> (make one with "
                f"data.save_dataset=true or `python -m qtopt_torchrl.datasets from-checkpoint RUN_DIR OUT`)"
            )
    if mode == "mixed":
        for key in ("start", "end", "ramp_fraction"):
            value = float(cfg.data.online_fraction[key])
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"data.online_fraction.{key}={value} must be in [0, 1]")
    if mode == "offline" and cfg.data.save_dataset:
        raise ConfigError("data.save_dataset=true with data=offline: nothing is collected offline, so there is no buffer to save")


def _validate_extensions(cfg: DictConfig) -> None:
    """The Rainbow-style options: prioritized replay, PAL, noisy nets."""
    if cfg.replay.name == "per":
        if cfg.replay.prioritize not in ("data", "training", "both"):
            raise ConfigError(f"replay.prioritize={cfg.replay.prioritize!r} is not one of data, training, both")
        if not float(cfg.replay.alpha) >= 0:
            raise ConfigError(f"replay.alpha={cfg.replay.alpha} must be >= 0")
        for key in ("beta_start", "beta_end"):
            if not 0.0 <= float(cfg.replay[key]) <= 1.0:
                raise ConfigError(f"replay.{key}={cfg.replay[key]} must be in [0, 1]")
        if not float(cfg.replay.eps) > 0:
            raise ConfigError(f"replay.eps={cfg.replay.eps} must be > 0 (no priority may be zero)")
        if cfg.replay.prioritize in ("training", "both"):
            batches = cfg.replay.get("training_buffer_batches", 1)
            if not (isinstance(batches, int) and not isinstance(batches, bool) and batches >= 2):
                raise ConfigError(
                    f"replay.training_buffer_batches={batches!r} must be an integer >= 2: a prioritized training "
                    f"buffer of one Bellman batch is overwritten before its priorities are read"
                )
            size = cfg.training.buffer_size
            if size is not None and size <= cfg.batch_size:
                raise ConfigError(
                    f"training.buffer_size={size} with replay.prioritize={cfg.replay.prioritize}: a prioritized "
                    f"training buffer of one batch samples uniformly; set it above batch_size ({cfg.batch_size}) "
                    f"or null (replay.training_buffer_batches x batch_size)"
                )
        if cfg.loss.name == "pal":
            raise ConfigError(
                "loss=pal with replay=per corrects for prioritization twice: use loss=pal with "
                "replay=uniform (PAL is the paper's alternative to PER), or PER with loss=huber|mse"
            )
    if cfg.loss.name in ("huber", "pal") and not float(cfg.loss.kappa) > 0:
        raise ConfigError(f"loss.kappa={cfg.loss.kappa} must be > 0")
    if cfg.loss.name == "pal" and not float(cfg.loss.alpha) >= 0:
        raise ConfigError(f"loss.alpha={cfg.loss.alpha} must be >= 0")
    if cfg.exploration.name == "noisy":
        if not float(cfg.exploration.sigma_init) > 0:
            raise ConfigError(f"exploration.sigma_init={cfg.exploration.sigma_init} must be > 0")
        if float(cfg.exploration.epsilon) != 0.0:
            raise ConfigError(
                f"exploration.epsilon={cfg.exploration.epsilon} with exploration=noisy: noisy nets replace "
                f"epsilon-greedy (the paper sets it to 0); use exploration=epsilon for epsilon-greedy"
            )


def _validate_distributed(cfg: DictConfig) -> None:
    """``distributed=ray``: Ray installed, actor counts, intervals, resources (conf/distributed/ray.yaml)."""
    dist = cfg.get("distributed")
    if dist is None or dist.get("name", "none") == "none":
        return
    if dist.name != "ray":
        raise ConfigError(f"distributed.name={dist.name!r} is not one of none, ray")
    from qtopt_torchrl.distributed import require_ray

    require_ray()

    def integer(key: str, low: int):
        value = dist[key]
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= low):
            raise ConfigError(f"distributed.{key}={value!r} must be an integer >= {low}")

    for key in ("collectors", "bellman_updaters", "bellman_inflight", "policy_sync_interval",
                "target_sync_interval", "threads"):
        integer(key, 1)
    integer("max_restarts", -1)
    if dist.num_cpus is not None and not (isinstance(dist.num_cpus, int) and dist.num_cpus > 0):
        raise ConfigError(f"distributed.num_cpus={dist.num_cpus!r} must be an integer > 0 or null")
    if dist.address is None or not isinstance(dist.address, str):
        raise ConfigError(f"distributed.address={dist.address!r} must be empty, auto or host:port")
    for group in ("collector_resources", "bellman_resources", "buffer_resources"):
        for key, value in dist[group].items():
            if key == "num_cpus" and value == "auto" and group != "buffer_resources":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise ConfigError(f"distributed.{group}.{key}={value!r} must be a number >= 0"
                                  + (" or auto" if key == "num_cpus" and group != "buffer_resources" else ""))
    if cfg.data.save_dataset:
        raise ConfigError(
            "data.save_dataset=true is not supported with distributed=ray: make the dataset from the run's "
            "checkpoint with `python -m qtopt_torchrl.datasets from-checkpoint RUN_DIR OUT`"
        )
