"""Gymnasium env ids, without torch: whether an id is registered (the paper's PyBullet tasks registered first) and
whose it is, for the config checks that run before torch loads (``config.validate``); ``envs`` builds the envs.
"""
from __future__ import annotations

import contextlib
import ctypes
import importlib
import os
import sys

import gymnasium as gym

from qtopt_torchrl.errors import ConfigError


@contextlib.contextmanager
def quiet_stdout(stderr: bool = False):
    """Send C-level stdout (and with ``stderr``, stderr) to /dev/null for the duration (pybullet prints
    ``argv[0]=`` per client, and its build time to stderr when it is first imported).

    The C stdio buffer is flushed on both sides, so nothing printed inside leaks out later.
    """
    fds = (1, 2) if stderr else (1,)
    try:
        libc = ctypes.CDLL("libc.so.6")
        saved = [os.dup(fd) for fd in fds]
    except OSError:  # not glibc, or no file descriptor 1: leave stdout alone
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    libc.fflush(None)
    devnull = os.open(os.devnull, os.O_WRONLY)
    for fd in fds:
        os.dup2(devnull, fd)
    try:
        yield
    finally:
        libc.fflush(None)
        for fd, copy in zip(fds, saved):
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


def _register_pybullet() -> None:
    with quiet_stdout():
        import pybullet_envs_gymnasium  # noqa: F401  (registers the *BulletEnv-v0 ids)


def check_env_id(env_id: str) -> gym.envs.registration.EnvSpec:
    """The Gymnasium spec of ``env_id``, or a one-line ``ConfigError`` naming what is accepted. ``module:Id`` is
    Gymnasium's form for an env a user's module registers: the module is imported first, as ``gym.make`` does."""
    _register_pybullet()
    module, _, name = env_id.rpartition(":")
    if module:
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ConfigError(
                f"env.id={env_id!r}: module {module!r} cannot be imported ({err}); it must be importable from "
                f"here (run from its folder with PYTHONPATH=., or pip install it) and register {name!r} with "
                f"gymnasium.register"
            ) from None
    try:
        return gym.spec(name)
    except gym.error.Error as err:
        raise ConfigError(
            f"unknown env id {env_id!r} ({err}); use one of the env/ configs "
            f"(reacher, halfcheetah, ant, hopper, walker2d, inverted_pendulum, pendulum) or "
            f"env.id=<any registered Gymnasium id with Box observations and actions>"
        ) from None


def is_pybullet(env_id: str) -> bool:
    """Whether ``env_id`` is registered by ``pybullet_envs_gymnasium`` (whose simulator states the critic
    diagnostic restores); a one-line ``ConfigError`` for an unknown id."""
    return "pybullet" in str(check_env_id(env_id).entry_point)
