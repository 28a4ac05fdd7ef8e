"""The command line's plumbing: it picks the trainer (single-process or distributed), and bad input becomes one
line on stderr and exit code 2."""
from __future__ import annotations

import contextlib
import copy
import os
import shutil
import sys
from pathlib import Path

from hydra.experimental.callback import Callback
from omegaconf import OmegaConf

from qtopt_torchrl.errors import ConfigError, RunInterrupted, RunStopped

_created_run_dir: Path | None = None  # the run dir Hydra is about to create for this process (StartupCheck)


def distributed(cfg) -> bool:
    """Whether ``cfg`` trains on Ray (``distributed=ray``); then Ray must be installed (one line saying how)."""
    if OmegaConf.select(cfg, "distributed.name", default="none") != "ray":
        return False
    from qtopt_torchrl.distributed import require_ray

    require_ray()
    return True


def trainer_class(cfg):
    """The trainer ``cfg`` asks for: the single-process ``Trainer``, or ``DistributedTrainer`` (Ray's) with
    ``distributed=ray``. The config checks know neither: the choice is the command line's, here."""
    if distributed(cfg):
        from qtopt_torchrl.distributed import distributed_trainer

        return distributed_trainer()
    from qtopt_torchrl.trainer import Trainer

    return Trainer


def train(cfg, run_dir: str | Path | None = None):
    """Train the agent ``cfg`` describes, in ``run_dir`` (default: Hydra's output directory); returns the
    last evaluation (``None`` for a finished run resumed)."""
    if run_dir is None:
        from hydra.core.hydra_config import HydraConfig

        run_dir = HydraConfig.get().runtime.output_dir if HydraConfig.initialized() else Path.cwd()
    return trainer_class(cfg)(cfg, run_dir).train()


@contextlib.contextmanager
def main_guard(on_config_error=None):
    """Turn ``ConfigError`` and ``RunStopped`` (``TrainingDiverged`` among them) into ``error: <one line>`` and
    exit 2, and Ctrl-C into one line and exit 130. (It imports nothing heavy: a refusal before training costs no
    torch import.)

    Args:
        on_config_error: called before exiting on a ``ConfigError`` (``run.py``: ``remove_unstarted_run``).
    """
    try:
        yield
    except RunInterrupted as err:  # (Ctrl-C in training: the trainer's line says where it stopped and how to resume)
        print(err, file=sys.stderr)
        sys.exit(130)
    except KeyboardInterrupt:  # (Ctrl-C before training: nothing of the run was written)
        if on_config_error is not None:
            on_config_error()
        print("stopped (Ctrl-C) before training started: nothing was written", file=sys.stderr)
        sys.exit(130)
    except (ConfigError, RunStopped) as err:
        if on_config_error is not None and isinstance(err, ConfigError):
            on_config_error()
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


def remove_unstarted_run() -> None:
    """A run refused at start-up leaves no folder behind: remove the run dir Hydra created for this
    process, unless the trainer got as far as writing its ``config.yaml`` (then the run had started)."""
    path = _created_run_dir
    if path is not None and path.is_dir() and not (path / "config.yaml").exists():
        shutil.rmtree(path, ignore_errors=True)


class StartupCheck(Callback):
    """Hydra callback (``conf/config.yaml``): before Hydra creates the run dir or writes its ``.hydra/``
    files, check every config value and what the run dir holds (``config.check_run``); a refusal is
    one line and exit 2, a finished run's resume says so and exits 0, and nothing is created or changed."""

    def on_run_start(self, config, **kwargs) -> None:
        global _created_run_dir
        from hydra.core.hydra_config import HydraConfig
        from omegaconf import open_dict, read_write

        from qtopt_torchrl.config import check_memory, check_run, finished_message, validate

        try:
            HydraConfig.instance().set_config(config)  # (so that hydra: interpolations resolve)
            run_dir = Path(str(config.hydra.run.dir)).absolute()
            cfg = copy.deepcopy(config)
            with read_write(cfg), open_dict(cfg):
                del cfg["hydra"]
            validate(cfg)
            distributed(cfg)  # (Ray installed, where the run needs it)
            from qtopt_torchrl.loggers import check_backend

            check_backend(cfg)  # (the logger's package installed)
            from qtopt_torchrl.envs import check_env_id, check_spaces  # (imports TorchRL: after the cheap checks)

            check_env_id(cfg.env.id)
            spaces = check_spaces(cfg.env.id)  # (made once: its dependencies are installed, its spaces are Boxes)
            check_memory(cfg, spaces.observation_dim, spaces.action_dim)
            state = check_run(cfg, run_dir)
        except ConfigError as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)
        if state == "finished":
            print(finished_message(cfg, run_dir), file=sys.stderr)
            sys.exit(0)
        _created_run_dir = None if run_dir.exists() else run_dir


def silence_c_stdout() -> None:
    """Send what C extensions print to stdout (pybullet's banner, ``argv[0]=`` per client) to
    /dev/null for the rest of the process; Python's ``sys.stdout`` keeps the real stdout.

    pybullet prints through a C buffer that is flushed at exit, so it would otherwise land after a
    command's real output (a JSON document, say) or inside the progress bar.
    """
    try:
        saved = os.dup(1)
        devnull = os.open(os.devnull, os.O_WRONLY)
    except OSError:
        return
    sys.stdout.flush()
    os.dup2(devnull, 1)
    os.close(devnull)
    sys.stdout = os.fdopen(saved, "w", buffering=1)


def check_override_keys(argv: list[str], conf_dir: Path) -> None:
    """Refuse, with one line, a command-line override whose key no config of ``conf_dir`` has (a typo:
    Hydra would print four lines and a hint about HYDRA_FULL_ERROR) or a group option that does not exist.

    Known keys: ``config.yaml``'s, and for each group those of any of its options (under the group's
    name, or at the top for ``# @package _global_`` files). ``+key``/``++key``/``~key`` overrides,
    ``hydra.*`` and ``hydra/*`` are Hydra's own and pass untouched, as do flags (``-m``, ``--cfg``).
    """
    import difflib

    import yaml

    def flatten(node, prefix=""):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "defaults":
                    continue
                yield f"{prefix}{key}"
                yield from flatten(value, f"{prefix}{key}.")

    keys = set(flatten(yaml.safe_load((conf_dir / "config.yaml").read_text())))
    groups = {}
    for group in sorted(p for p in conf_dir.iterdir() if p.is_dir()):
        groups[group.name] = sorted(f.stem for f in group.glob("*.yaml"))
        for option in group.glob("*.yaml"):
            text = option.read_text()
            global_package = "# @package _global_" in text.splitlines()[:3]  # (Hydra's header: the file's top)
            keys |= set(flatten(yaml.safe_load(text) or {}, "" if global_package else f"{group.name}."))
    for arg in argv[1:]:
        if arg.startswith(("-", "+", "~", "hydra.", "hydra/")) or "=" not in arg or "@" in arg.split("=", 1)[0]:
            continue
        key, value = arg.split("=", 1)
        if key in groups:
            values = value.split(",") if any(a in ("-m", "--multirun") for a in argv) else [value]
            for option in values:
                if option.strip() not in groups[key] and option.strip() not in ("null", ""):
                    raise ConfigError(f"{key}={option.strip()}: no such option; choose one of {', '.join(groups[key])} "
                                      f"(conf/{key}/*.yaml)")
        elif key not in keys:
            close = difflib.get_close_matches(key, sorted(keys), n=1, cutoff=0.6) or [
                k for k in sorted(keys) if k.endswith("." + key)][:1]
            hint = f"; did you mean {close[0]}?" if close else "; `python run.py --help` lists the keys"
            raise ConfigError(f"{key}: no such config key{hint} (+{key}=... adds a new one)")
