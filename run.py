"""Command line: ``python run.py [overrides]`` trains one agent; ``python run.py -m ...`` sweeps."""
from __future__ import annotations

import signal
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))  # runnable from any directory

import qtopt_torchrl.config  # noqa: E402,F401  (registers the config resolvers: run_name, scale_frames, config_help)
import qtopt_torchrl.sweeps  # noqa: E402,F401  (registers the sweep resolvers: job_dir, sweep_name)
from qtopt_torchrl.cli import check_override_keys, main_guard, remove_unstarted_run, silence_c_stdout  # noqa: E402


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float | None:
    from qtopt_torchrl import train
    from qtopt_torchrl.errors import RunInterrupted
    from qtopt_torchrl.sweeps import in_multirun, job_score, prepare_job, record_failure

    if in_multirun():  # one failed job must not stop the sweep: record it and go on
        try:
            plan = prepare_job(cfg)  # a rerun of the sweep: skip a finished job, resume a stopped one
            if plan.cfg is None:
                return plan.score
            result = train(plan.cfg)
            return job_score(cfg, Path(HydraConfig.get().runtime.output_dir), getattr(result, "return_mean", None))
        except (RunInterrupted, KeyboardInterrupt) as err:  # Ctrl-C stops the sweep, not just this job
            print(f"{err or 'stopped (Ctrl-C)'}; the same command run again resumes the sweep", file=sys.stderr)
            sys.exit(130)
        except Exception as err:  # noqa: BLE001
            record_failure(err)
            return None
    else:
        with main_guard(on_config_error=remove_unstarted_run):
            result = train(cfg)
    return None if result is None else result.return_mean


def _cfg_without_multirun(argv: list[str]) -> list[str]:
    """``run.py -m ... --cfg job`` (Hydra refuses -m with --cfg): show the config without the sweep."""
    inspect = any(a in ("--cfg", "-c", "--info", "-i") or a.startswith(("--cfg=", "--info=")) for a in argv)
    if inspect and any(a in ("-m", "--multirun") for a in argv):
        print("(--cfg and --info show one job's config: the sweep's parameters are under hydra.sweeper.params)",
              file=sys.stderr)
        return [a for a in argv if a not in ("-m", "--multirun")]
    return argv


if __name__ == "__main__":
    # Ctrl-C (SIGINT) stops a run with one line even where the parent started it with SIGINT ignored (a test
    # runner's worker, a job runner), which Python would otherwise inherit
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.argv = _cfg_without_multirun(sys.argv)
    with main_guard():  # a typo in a key or a group option: one line, before Hydra composes anything
        check_override_keys(sys.argv, Path(__file__).resolve().parent / "conf")
    silence_c_stdout()  # pybullet's C-level prints would interleave with the progress bar
    main()
    from qtopt_torchrl import sweeps

    if sweeps.SWEEP_FAILED:  # the sweep went on past its failed jobs; its exit status still says they failed
        sys.exit(1)
