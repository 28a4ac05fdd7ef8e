"""Checks of a composed config, run before anything is built: one line per problem, naming the key."""
from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path
from typing import NamedTuple

from omegaconf import DictConfig, OmegaConf

from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.settings import BLOCKS, Bool, Choice, Float, Int, Sizes, Str, value_of


def scale_frames(frames, scale) -> int:
    """``${scale_frames:F,S}``: a frame budget ``F`` scaled by ``S`` (experiments' ``frames_scale``)."""
    return max(1, int(round(float(frames) * float(scale))))


if not OmegaConf.has_resolver("scale_frames"):
    OmegaConf.register_new_resolver("scale_frames", scale_frames)


def scalar_critic_only(critic, value):
    """``${scalar_critic_only:${agent.critic},V}``: ``V`` for a registered scalar critic, 0 for a distributional
    one (the class's ``distributional``, the flag ``objectives.make_loss`` picks the loss by) or an unknown name
    (refused by ``validate``). ``recipe=tuned``'s target smoothing: the quantile losses (Q2R-Opt, Q2F-Opt) do not
    smooth their targets, so under that recipe they train without it (an explicit ``stabilizers.target_noise`` is
    refused)."""
    from qtopt_torchrl.modules.registry import critic_class

    try:
        distributional = getattr(critic_class(str(critic)), "distributional", False)
    except ValueError:
        return 0.0
    return 0.0 if distributional else float(value)


if not OmegaConf.has_resolver("scalar_critic_only"):
    OmegaConf.register_new_resolver("scalar_critic_only", scalar_critic_only)


def run_name(env, agent, variant, replay, prioritize, exploration, loss, data, distributed) -> str:
    """``${run_name:...}`` (``hydra.run.dir``): a run folder that says what it holds, e.g.
    ``reacher-qtopt-per-noisy-mixed-ray``: the env, the agent, then the variant and every choice that
    differs from the default that the variant's name does not already say (the default variant, ``tuned``, goes
    unsaid; the paper's ``vanilla`` is said)."""
    words = [str(env), str(agent)]
    if variant and variant != "tuned":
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

def critic_names() -> tuple[str, ...]:
    """``agent.critic``'s options: the registered critics (``modules.registry``)."""
    from qtopt_torchrl.modules.registry import CRITICS

    return tuple(CRITICS)


def element_loss_names() -> tuple[str, ...]:
    """``loss.name``'s options: the registered element losses (``objectives.elements``)."""
    from qtopt_torchrl.objectives.elements import ELEMENT_LOSSES

    return tuple(ELEMENT_LOSSES)


UNIT = dict(low=0.0, high=1.0)
# Every key of conf/ that no block's dataclass states (settings.BLOCKS: cem, search, stabilizers), with its type
# and range, checked before anything is built or written. A key absent from the composed config (another group's
# key) is skipped; relations between keys follow. A Choice of a callable reads a registry's options.
SCHEMA = {
    "seed": Int(0, 2**32 - 1),  # (Gymnasium seeds must be non-negative; NumPy's fit in 32 bits)
    "total_frames": Int(1),
    "batch_size": Int(1),
    "gamma": Float(**UNIT),
    "resume": Bool(),
    "threads": Int(1, null=True),
    "frames_scale": Float(0.0, 1.0, lo_open=True),
    "experiment_name": Str(null=True),
    "variant_name": Str(),
    "collector.num_envs": Int(1),
    "collector.kind": Choice("vector", "serial", "parallel"),
    "precision.cem": Choice("auto", "fp32", "bf16"),
    "precision.fused": Bool(),
    "precision.compile": Bool(),
    "target.tau": Float(0.0, 1.0, lo_open=True),
    "target.lag": Int(1),
    "optim.lr": Float(0.0, lo_open=True),
    "optim.lr_final": Float(0.0, lo_open=True, null=True),
    "optim.max_grad_norm": Float(0.0, lo_open=True, null=True),
    "training.gpb": Int(1),
    "training.buffer_size": Int(1, null=True),
    "training.updates_per_rollout": Int(1),
    "eval.interval_frames": Int(1),
    "eval.episodes": Int(1),
    "eval.final_episodes": Int(0),
    "eval.objective": Choice("final", "auc"),
    "checkpoint.interval_frames": Int(1),
    "checkpoint.interval_minutes": Float(0.0, lo_open=True, null=True),
    "diagnose.interval_frames": Int(1, null=True),
    "diagnose.states": Int(1),
    "diagnose.actions": Int(2),
    "diagnose.episodes": Int(1),
    "diagnose.tolerance": Float(0.0, 1.0, lo_open=True, hi_open=True),
    "logging.backend": Choice("tensorboard", "csv", "wandb", "mlflow", "none"),
    "logging.tensorboard": Bool(),
    "logging.project": Str(),
    "logging.progress": Bool(),
    "env.name": Str(),
    "env.id": Str(),
    "env.max_episode_steps": Int(1, null=True),
    "env.paper_frames": Int(1),
    "agent.name": Str(),
    "agent.critic": Choice(critic_names),
    "agent.hidden_sizes": Sizes(),
    "agent.embedding_layer": Choice("first", "last"),
    "agent.action_layer": Int(1),
    "agent.num_quantiles": Int(1),
    "agent.num_cosines": Int(1),
    "agent.num_taus": Int(1),
    "agent.num_target_taus": Int(1),
    "agent.num_scoring_taus": Int(1),
    "agent.risk": Str(),
    "agent.risk_eta": Float(),
    "loss.name": Choice(element_loss_names),
    "loss.kappa": Float(0.0, lo_open=True),
    "loss.alpha": Float(0.0),
    "replay.name": Choice("uniform", "per"),
    "replay.capacity": Int(1),
    "replay.prioritize": Choice("data", "training", "both"),
    "replay.training_buffer_batches": Int(1),
    "replay.alpha": Float(0.0),
    "replay.beta_start": Float(**UNIT),
    "replay.beta_end": Float(**UNIT),
    "replay.eps": Float(0.0, lo_open=True),
    "exploration.name": Choice("epsilon", "noisy", "gaussian"),
    "exploration.epsilon": Float(**UNIT),
    "exploration.sigma_init": Float(0.0, lo_open=True),
    "exploration.sigma": Float(0.0, lo_open=True),
    "data.mode": Choice("online", "mixed", "offline"),
    "data.offline_path": Str(null=True),
    "data.warmup_frames": Int(0),
    "data.rollout_frames": Int(1, null=True),
    "data.save_dataset": Bool(),
    "data.dataset_path": Str(null=True),
    "data.online_fraction.start": Float(**UNIT),
    "data.online_fraction.end": Float(**UNIT),
    "data.online_fraction.ramp_fraction": Float(**UNIT),
    "distributed.name": Choice("none", "ray"),
    "distributed.address": Str(empty=True),
    "distributed.num_cpus": Int(1, null=True),
    "distributed.collectors": Int(1),
    "distributed.bellman_updaters": Int(1),
    "distributed.bellman_inflight": Int(1),
    "distributed.policy_sync_interval": Int(1),
    "distributed.target_sync_interval": Int(1),
    "distributed.max_restarts": Int(-1),
    "distributed.threads": Int(1),
    "distributed.worker_logs": Bool(),
}
# The keys of conf/ that neither SCHEMA nor a block's dataclass states (a key, or every key under it), each checked
# where named.
CHECKED_ELSEWHERE = {
    "device": "_check_device: auto, cpu, cuda or cuda:N, and CUDA only where it is present",
    "distributed.collector_resources": "_validate_distributed: Ray resources, each a number >= 0 (num_cpus: or auto)",
    "distributed.bellman_resources": "_validate_distributed: Ray resources, each a number >= 0 (num_cpus: or auto)",
    "distributed.buffer_resources": "_validate_distributed: Ray resources, each a number >= 0",
}


def _non_finite(node, prefix: str = ""):
    """The first key under ``node`` holding NaN or an infinity (also keys the schema does not know)."""
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for key, value in items:
        name = f"{prefix}{key}" if isinstance(node, dict) else f"{prefix[:-1]}[{key}]"
        if isinstance(value, float) and not math.isfinite(value):
            return name, value
        if isinstance(value, (dict, list)):
            found = _non_finite(value, name + ".")
            if found:
                return found
    return None


def _check_device(value) -> None:
    """``auto``, ``cpu``, ``cuda`` or ``cuda:N``, and CUDA only where it is present."""
    import re

    if not isinstance(value, str) or not re.fullmatch(r"auto|cpu|cuda(:\d+)?", value):
        raise ConfigError(f"device={value!r} is not one of auto, cpu, cuda, cuda:N")
    if value.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"device={value} but this machine has no CUDA device: use device=cpu (or auto)")
        index = int(value.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise ConfigError(
                f"device={value} but this machine has {torch.cuda.device_count()} CUDA device(s): "
                f"use cuda:0 to cuda:{torch.cuda.device_count() - 1}"
            )


def _interpolated(cfg: DictConfig, key: str) -> bool:
    """Whether ``key``'s value is an interpolation: resolving it may import the parts (torch), as a resolver such as
    ``scalar_critic_only`` reads a registry."""
    parent, _, leaf = key.rpartition(".")
    node = OmegaConf.select(cfg, parent) if parent else cfg
    # (``leaf in node`` would resolve the value: its keys do not)
    return isinstance(node, DictConfig) and leaf in node.keys() and OmegaConf.is_interpolation(node, leaf)


def _check_blocks(cfg: DictConfig, light: bool | None) -> None:
    """The blocks with a dataclass (``settings.BLOCKS``), each checked by building it (``Block.of``): before torch
    loads where none of its values is an interpolation; else then only the values written as they are
    (``Block.check_written``), and the whole block after it."""
    for name, cls in BLOCKS.items():
        node = OmegaConf.select(cfg, name, default=None)
        interpolated = isinstance(node, DictConfig) and any(OmegaConf.is_interpolation(node, key) for key in node)
        if light is None or light != interpolated:
            cls.of(cfg)
        elif light:
            cls.check_written(cfg)


def check_types(cfg: DictConfig, light: bool | None = None) -> None:
    """Every key of ``SCHEMA`` and of the blocks' dataclasses (``settings.BLOCKS``) present in ``cfg`` has its type
    and range; no value anywhere is NaN or inf.

    ``light=True`` checks only what needs no import of the parts (most keys: a typo is refused in about a
    second, before torch loads); ``light=False`` the rest (registry options, interpolated values, the resolved
    config's non-finite values); ``None`` both."""
    for key, rule in SCHEMA.items():
        reads_registry = (isinstance(rule, Choice) and rule.reads_registry) or _interpolated(cfg, key)
        if light is not None and reads_registry == light:
            continue
        present, value = value_of(cfg, key)
        message = rule.message(key, value) if present else None
        if message:
            raise ConfigError(message)
    _check_blocks(cfg, light)
    # (unresolved, an interpolation is a string, not a non-finite float: light=True sees the written values)
    found = _non_finite(OmegaConf.to_container(cfg, resolve=light is not True))
    if found:
        raise ConfigError(f"{found[0]}={found[1]} must be a finite number")
    if light is not False:
        _check_device(cfg.get("device", "auto"))


def validate(cfg: DictConfig) -> None:
    """Raise ``ConfigError`` naming the first bad or inconsistent key of ``cfg``: each key's type and range
    (``SCHEMA``, the blocks' dataclasses: ``check_types``), then the relations between keys. What needs no torch
    comes first (a bad value through ``run.py`` is refused in about a second); the registries' options and the
    parts' own checks last."""
    if cfg.data.mode in ("mixed", "offline") and (
        OmegaConf.is_missing(cfg.data, "offline_path") or not cfg.data.offline_path
    ):
        raise ConfigError(
            f"data={cfg.data.mode} needs a dataset: pass data.offline_path=<dataset dir> (make one with "
            f"data.save_dataset=true or `python -m qtopt_torchrl.datasets from-checkpoint RUN_DIR OUT`)"
        )
    check_types(cfg, light=True)
    if float(cfg.frames_scale) != 1 and not cfg.get("experiment_name"):
        # only an experiment's budget is frames_scale x the paper's: elsewhere it would be silently ignored
        raise ConfigError(
            f"frames_scale={cfg.frames_scale} scales an experiment's budget (python run.py -m experiment=fig5_pal "
            f"frames_scale={cfg.frames_scale}); for one run set total_frames instead (total_frames="
            f"{scale_frames(cfg.total_frames, cfg.frames_scale)})"
        )
    if "collector" in cfg:
        if cfg.collector.num_envs > 1 and OmegaConf.select(cfg, "distributed.name", default="none") != "none":
            raise ConfigError("collector.num_envs > 1 is for the single-process loop: with distributed=ray "
                              "scale out with distributed.collectors")
    if cfg.training.buffer_size is not None and cfg.training.buffer_size < cfg.batch_size:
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
    search_kind = OmegaConf.select(cfg, "search.kind", default="cem")
    if OmegaConf.select(cfg, "cem.start", default="centre") == "proposal" and search_kind != "proposal":
        raise ConfigError(
            f"cem.start=proposal starts the acting CEM at the target search's learned proposal, and "
            f"search.kind={search_kind} has none: set search.kind=proposal (recipe=lean_proposal) or cem.start=centre"
        )
    _validate_extensions(cfg)
    _validate_data(cfg)
    _validate_distributed(cfg)
    if OmegaConf.select(cfg, "diagnose.interval_frames", default=None) is not None:
        from qtopt_torchrl.env_ids import is_pybullet  # (Gymnasium's registry, no torch)

        if not is_pybullet(cfg.env.id):
            raise ConfigError(f"diagnose.interval_frames needs a PyBullet env (the probe restores its simulator "
                              f"states), not {cfg.env.id!r}: set diagnose.interval_frames=null")
    # (from here on the checks import the parts: torch, TensorDict)
    check_types(cfg, light=False)
    _validate_loss(cfg)
    _validate_parts(cfg)


# Keys a resume may change (the rest must equal the run's config.yaml): the budget, and what only
# says how the run is watched or placed. distributed.* is placement: checkpoints resume across modes.
RESUMABLE = ("total_frames", "frames_scale", "resume", "threads", "logging.", "checkpoint.",
             "eval.final_episodes", "distributed.")


def _flatten(node, prefix: str = "") -> dict:
    out = {}
    for key, value in node.items():
        if isinstance(value, dict) and value:
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


class Difference(NamedTuple):
    """A dotted key whose value differs between a config and a run's; ``str`` is ``key=new (the run: old)``."""

    key: str
    new: object
    old: object

    def __str__(self) -> str:
        def show(value) -> str:
            return "<absent>" if value is _ABSENT else repr(value)

        return f"{self.key}={show(self.new)} (the run: {show(self.old)})"


_ABSENT = object()


def config_differences(new: dict, old: dict, ignored: tuple[str, ...] = RESUMABLE) -> list[Difference]:
    """The keys that differ between two resolved configs, ``new`` and the run's ``old``, sorted, less ``ignored``
    (a key, or every key under a prefix ending in ``.``): what a resume (``RESUMABLE``) or a sweep's rerun
    (``sweeps.IGNORED_KEYS``) may change.

    A key the run's config does not have was added to the library after the run started (its default keeps
    the old behaviour): it does not count, so runs and sweeps started before an upgrade still resume.
    """
    a, b = _flatten(new), _flatten(old)

    def counted(key: str) -> bool:
        return not any(key == k or (k.endswith(".") and key.startswith(k)) for k in ignored)

    return [
        Difference(key, a.get(key, _ABSENT), b[key])
        for key in sorted(b) if counted(key) and a.get(key, _ABSENT) != b[key]
    ]


def write_atomically(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename: a kill leaves old or new, never half."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _saved_config(run_dir: Path, checkpoint: Path | None) -> dict | None:
    """The run's resolved config: its ``config.yaml``, else the one in its checkpoint's manifest."""
    from qtopt_torchrl.checkpoint import read_manifest

    if (run_dir / "config.yaml").is_file():
        try:
            saved = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"), resolve=True)
        except Exception as err:  # noqa: BLE001  (a hand-edited or damaged file)
            raise ConfigError(f"{run_dir / 'config.yaml'} cannot be read ({str(err).splitlines()[0]})") from None
        if isinstance(saved, dict):
            return saved
    if checkpoint is not None:
        return read_manifest(checkpoint).get("config")
    return None


def finished_message(cfg: DictConfig, run_dir: Path) -> str:
    """What resuming a finished run prints."""
    final = "final_eval.json written" if cfg.eval.final_episodes else "eval.final_episodes=0"
    return (
        f"{run_dir} is a finished run (its checkpoint is at total_frames={cfg.total_frames} or past it, {final}): "
        f"nothing was changed; pass a larger total_frames with resume=true to train it on"
    )


def check_run(cfg: DictConfig, run_dir) -> str:
    """What starting ``cfg`` in ``run_dir`` does, refusing (one line) whatever would corrupt a run.

    Returns ``"fresh"`` (a new run), ``"resume"`` (continue from the checkpoint), ``"restart"``
    (``resume=true`` in a run killed before its first checkpoint: it starts again from frame 0) or
    ``"finished"`` (``resume=true`` in a run already trained to ``total_frames``: nothing to do).
    Reads only small files (``config.yaml``, the checkpoint's manifest), before anything is built.
    """
    run_dir = Path(run_dir)
    for path in (run_dir, run_dir / "checkpoint", run_dir / "checkpoint.old"):
        if path.exists() and not path.is_dir():  # (a checkpoint path that is a file would be skipped, then fail)
            raise ConfigError(f"{path} is a file, not a {'run' if path == run_dir else 'checkpoint'} directory: move "
                              f"it away or choose another hydra.run.dir (nothing was changed)")
    state = _run_state(cfg, run_dir)
    if state != "finished":
        _check_dataset_paths(cfg, run_dir, resumed=state in ("resume", "restart"))
    return state


def _run_state(cfg: DictConfig, run_dir: Path) -> str:
    from qtopt_torchrl.checkpoint import find_checkpoint, verify_checkpoint

    checkpoint = find_checkpoint(run_dir)
    if not cfg.resume:
        if checkpoint is not None or (run_dir / "eval.csv").exists():
            again = "" if checkpoint is not None else " (it holds no checkpoint yet: it starts again from frame 0)"
            raise ConfigError(
                f"{run_dir} already holds a run: pass resume=true to continue it{again}, or choose another "
                f"hydra.run.dir (nothing there was changed)"
            )
        return "fresh"
    saved = _saved_config(run_dir, checkpoint)
    if saved is None:
        raise ConfigError(
            f"resume=true but {run_dir} holds no checkpoint: pass hydra.run.dir=<the run's directory>"
        )
    differences = config_differences(OmegaConf.to_container(cfg, resolve=True), saved)
    if differences:
        raise ConfigError(
            f"resume=true with a config that differs from the run's in {run_dir}: {'; '.join(map(str, differences))}. "
            f"Only {', '.join(k.rstrip('.') + ('.*' if k.endswith('.') else '') for k in RESUMABLE)} may "
            f"change on resume: pass the run's values (nothing was loaded or changed)"
        )
    if checkpoint is None:
        return "restart"
    frames = verify_checkpoint(checkpoint).get("frames")  # (a damaged checkpoint is refused before any build)
    # Lowered below the checkpoint (not merely overshot by a batched step or an offline round): config.yaml would
    # then say a budget the results are past.
    lowered = isinstance(saved.get("total_frames"), int) and cfg.total_frames < saved["total_frames"]
    if lowered and isinstance(frames, int) and frames > cfg.total_frames:
        raise ConfigError(
            f"resume=true with total_frames={cfg.total_frames}, below the checkpoint's {frames} frames in {run_dir}: "
            f"a resume may raise the budget, not lower it; pass total_frames >= {frames} (nothing was changed)"
        )
    final_written = (run_dir / "final_eval.json").is_file() or cfg.eval.final_episodes == 0
    if isinstance(frames, int) and frames >= cfg.total_frames and final_written:
        return "finished"
    return "resume"


def saved_dataset_is_own(cfg: DictConfig, target: Path) -> bool:
    """Whether the dataset at ``target`` was saved by this run (its manifest's config is ``cfg`` but for the
    keys that may change on resume): a resumed run replaces it at its end instead of refusing the path."""
    from qtopt_torchrl.data.datasets import read_manifest

    try:
        saved = read_manifest(target).get("config")
    except ConfigError:
        return False
    return isinstance(saved, dict) and not config_differences(OmegaConf.to_container(cfg, resolve=True), saved)


def _check_dataset_paths(cfg: DictConfig, run_dir: Path, resumed: bool = False) -> None:
    """The dataset a run reads exists and can train; the one it will save can be written (a resumed run
    may find there the dataset it saved before: it replaces that one)."""
    from qtopt_torchrl.data.datasets import check_serves, read_manifest

    if cfg.data.mode in ("mixed", "offline"):
        try:
            manifest = read_manifest(cfg.data.offline_path, cfg.env.name, OmegaConf.select(cfg, "env.paper_frames"))
        except ConfigError as err:
            raise ConfigError(f"data.offline_path: {err}") from None
        n_step = OmegaConf.select(cfg, "stabilizers.n_step", default=1)
        try:
            check_serves(cfg.data.offline_path, manifest, n_step, float(cfg.gamma))
        except ConfigError as err:
            raise ConfigError(f"data.offline_path: {err}") from None
        size = manifest.get("num_transitions")
        if cfg.data.mode == "offline" and isinstance(size, int) and size < cfg.batch_size:
            raise ConfigError(
                f"data=offline with a dataset of {size} transitions ({cfg.data.offline_path}) and "
                f"batch_size={cfg.batch_size}: no update could run; use batch_size <= {size} or a larger dataset"
            )
    if cfg.data.get("save_dataset"):
        target = Path(cfg.data.dataset_path or run_dir / "dataset")
        key = "data.dataset_path" if cfg.data.dataset_path else "data.save_dataset (to <run dir>/dataset)"
        if target.exists() and not (resumed and saved_dataset_is_own(cfg, target)):
            raise ConfigError(f"{key}: {target} already exists (not saved by this run), and the run would end "
                              f"by failing to save there: choose another data.dataset_path or delete it first")
        problem = _cannot_create(target.parent)
        if problem:
            raise ConfigError(f"{key}: {target} cannot be written: {problem}; the run would end by failing to "
                              f"save there: choose another data.dataset_path")


def _cannot_create(directory: Path) -> str | None:
    """Why a file cannot be created in ``directory``, or ``None``: tried, not guessed (``os.access`` says yes to
    root under ``/proc``), by creating the missing folders and a probe file, then removing all of them."""
    import tempfile

    missing = [p for p in (directory, *directory.parents) if not p.exists()]
    parent = missing[-1].parent if missing else directory
    if not parent.is_dir():
        return f"{parent} is not a writable directory (it is a file)"
    made = []
    try:
        for folder in reversed(missing):
            folder.mkdir()
            made.append(folder)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".qtopt-probe-"):
            pass
        return None
    except OSError as err:
        return f"{parent} is not a writable directory (creating {err.filename or directory}: {err.strerror or err})"
    finally:
        for folder in reversed(made):
            with contextlib.suppress(OSError):
                folder.rmdir()


def available_memory() -> int:
    """Bytes of memory this machine can give a new allocation: ``MemAvailable`` of ``/proc/meminfo``, else its
    physical memory (``os.sysconf``)."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def transition_bytes(cfg: DictConfig, observation_dim: int, action_dim: int) -> int:
    """Bytes a data buffer's slot takes: float32 observation, next observation, action and reward, three bool flags,
    the float32 discount of n-step returns, and a prioritized buffer's two float64 trees."""
    n_step = OmegaConf.select(cfg, "stabilizers.n_step", default=1)
    return (4 * (2 * observation_dim + action_dim + 1) + 3 + (4 if n_step > 1 else 0)
            + (16 if cfg.replay.name == "per" else 0))


def check_memory(cfg: DictConfig, observation_dim: int, action_dim: int, available: int | None = None) -> None:
    """Refuse (one line) data buffers that cannot fit in memory: ``replay.capacity`` slots (allocated whole at the
    first write, where a run that does not fit is killed or ends in a traceback) plus a mixed or offline run's
    dataset, against ``available`` bytes (default: ``available_memory()``)."""
    per_slot = transition_bytes(cfg, observation_dim, action_dim)
    slots = cfg.replay.capacity if cfg.data.mode != "offline" else 0
    if cfg.data.mode in ("mixed", "offline"):
        from qtopt_torchrl.data.datasets import read_manifest

        with contextlib.suppress(ConfigError):  # (a dataset that cannot be read is check_run's refusal)
            slots += int(read_manifest(cfg.data.offline_path).get("num_transitions", 0))
    needed, available = slots * per_slot, available_memory() if available is None else available
    if needed > available:
        fits = max(cfg.batch_size, available // per_slot // 2)
        raise ConfigError(
            f"replay.capacity={cfg.replay.capacity}: the data buffers would take about {needed / 2**30:.1f} GiB "
            f"({per_slot} bytes a transition of {cfg.env.id}), more than the {available / 2**30:.1f} GiB of memory "
            f"available: use replay.capacity <= {fits} (the paper's is 500000)"
        )


def _validate_parts(cfg: DictConfig) -> None:
    """The parts' own checks, stated once, in their classes: the critic's (its constructor, run once at the
    config's sizes: risk measure, IQN's embedding layer, ...), and whether the element loss has the form the critic
    needs (``objectives.elements``: a quantile form for a distributional one). (The CEM's and the target search's
    are their dataclasses', ``check_types``'.)"""
    from qtopt_torchrl.modules.registry import build_critic, critic_class
    from qtopt_torchrl.objectives.elements import element_loss

    agent = OmegaConf.to_container(cfg.agent, resolve=True)
    cls = critic_class(agent["critic"])
    try:
        build_critic(agent, 1, 1, cls=cls)  # (one state and one action dimension: only the hidden sizes cost)
    except (TypeError, ValueError) as err:
        message = str(err)
        named = [f"agent.{key}={value!r}" for key, value in agent.items() if key in message and f"agent.{key}" not in message]
        raise ConfigError(f"{', '.join(named) + ': ' if named else ''}{message} (agent={agent['name']})") from None
    if getattr(cls, "distributional", False) and element_loss(cfg.loss.name).quantile is None:
        raise ConfigError(f"loss={cfg.loss.name} has no quantile form for agent={cfg.agent.name}: use loss=huber or loss=pal")


def _validate_data(cfg: DictConfig) -> None:
    """The data modes: online, mixed (offline dataset + online), offline."""
    mode = cfg.data.mode  # (data.offline_path of mixed and offline runs: validate's first check)
    if mode == "offline" and cfg.data.save_dataset:
        raise ConfigError("data.save_dataset=true with data=offline: nothing is collected offline, so there is no buffer to save")


def _validate_extensions(cfg: DictConfig) -> None:
    """The Rainbow-style options: prioritized replay's training buffer, noisy nets (PAL with PER: ``_validate_loss``)."""
    # (each key's type and range, replay.alpha's, kappa's, sigma_init's..., are SCHEMA's: these are relations)
    if cfg.replay.name == "per":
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
    if cfg.exploration.name == "noisy":
        if float(cfg.exploration.epsilon) != 0.0:
            raise ConfigError(
                f"exploration.epsilon={cfg.exploration.epsilon} with exploration=noisy: noisy nets replace "
                f"epsilon-greedy (the paper sets it to 0); use exploration=epsilon for epsilon-greedy"
            )


def _validate_loss(cfg: DictConfig) -> None:
    """The element loss with the replay: a loss that corrects for prioritized sampling itself (PAL) with PER."""
    if cfg.replay.name != "per":
        return
    from qtopt_torchrl.objectives.elements import ELEMENT_LOSSES, element_loss

    if element_loss(cfg.loss.name).corrects_sampling:
        others = "|".join(name for name, form in ELEMENT_LOSSES.items() if not form.corrects_sampling)
        raise ConfigError(
            f"loss={cfg.loss.name} with replay=per corrects for prioritization twice: use loss={cfg.loss.name} "
            f"with replay=uniform (PAL is the paper's alternative to PER), or PER with loss={others}"
        )


def _validate_distributed(cfg: DictConfig) -> None:
    """``distributed=ray``: actor counts, intervals, resources (conf/distributed/ray.yaml). Whether Ray is
    installed is the command line's check (``cli.distributed``): these checks import nothing of Ray's."""
    dist = cfg.get("distributed")
    if dist is None or dist.get("name", "none") == "none":
        return
    # (distributed.name, the actor counts, intervals, num_cpus and address are SCHEMA's; the resource groups' keys
    # are free: each is a Ray resource, checked here)
    for group in ("collector_resources", "bellman_resources", "buffer_resources"):
        for key, value in dist[group].items():
            if key == "num_cpus" and value == "auto" and group != "buffer_resources":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise ConfigError(f"distributed.{group}.{key}={value!r} must be a number >= 0"
                                  + (" or auto" if key == "num_cpus" and group != "buffer_resources" else ""))
    if OmegaConf.select(cfg, "search.kind", default="cem") != "cem":
        raise ConfigError(
            f"search.kind={cfg.search.kind} remembers each transition's argmax in the process that computes its "
            f"targets: with distributed=ray (several Bellman updaters, remote buffers) use search.kind=cem"
        )
    if OmegaConf.select(cfg, "stabilizers.n_step", default=1) > 1:
        raise ConfigError("stabilizers.n_step > 1 needs the single-process loop (distributed=none): Ray's "
                          "collectors write one-step transitions into the data buffer themselves")
    if cfg.data.save_dataset:
        raise ConfigError(
            "data.save_dataset=true is not supported with distributed=ray: make the dataset from the run's "
            "checkpoint with `python -m qtopt_torchrl.datasets from-checkpoint RUN_DIR OUT`"
        )
