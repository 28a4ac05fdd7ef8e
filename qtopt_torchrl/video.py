"""Video framing: a camera per env, aimed from the robot's own position, so its motion fills the frame.

PyBullet's own ``render()`` looks at the origin from 3 m (Reacher's 0.2 m arm is then a few pixels on a
checkerboard) or follows a walker from its default distance. ``render_frame`` instead places the camera
from ``FRAMINGS``: target the robot's root (Reacher's fixed base; a walker's torso, followed along the
floor at its starting height so the horizon stays put), at a distance and angle chosen per env.
Envs that are not PyBullet's (Pendulum-v1, ...) keep their own ``render()``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Framing:
    """Where the camera sits relative to the robot.

    Args:
        distance: metres from the target point.
        yaw: degrees around the vertical axis (0 looks along +y, from the robot's side for walkers).
        pitch: degrees of elevation (negative looks down).
        follow: the target moves with the robot's torso (walkers) or stays at its start (fixed bases).
        height: metres added to the target's starting height (aim a little above a walker's torso).
    """

    distance: float
    yaw: float
    pitch: float
    follow: bool
    height: float = 0.0


# Chosen by looking at frames of random-action episodes: Reacher's arena (targets within +-0.27 m) seen
# from above fills the frame; the walkers are seen side-on, close enough that a stride spans the picture.
FRAMINGS = {
    "ReacherBulletEnv-v0": Framing(distance=0.45, yaw=0.0, pitch=-80.0, follow=False),
    "InvertedPendulumBulletEnv-v0": Framing(distance=1.6, yaw=0.0, pitch=-10.0, follow=False, height=0.3),
    "HalfCheetahBulletEnv-v0": Framing(distance=1.3, yaw=0.0, pitch=-12.0, follow=True, height=-0.1),
    "HopperBulletEnv-v0": Framing(distance=2.0, yaw=0.0, pitch=-10.0, follow=True),
    "Walker2DBulletEnv-v0": Framing(distance=2.2, yaw=0.0, pitch=-10.0, follow=True),
    "AntBulletEnv-v0": Framing(distance=2.2, yaw=30.0, pitch=-35.0, follow=True),
}
DEFAULT_FRAMING = Framing(distance=2.0, yaw=0.0, pitch=-20.0, follow=True)
# PyBullet's own render(): 3 m away, 30 degrees down, at a walker's torso (Reacher: at the origin).
PYBULLET_FRAMING = Framing(distance=3.0, yaw=0.0, pitch=-30.0, follow=True)


def is_pybullet(env) -> bool:
    """Whether ``env`` (a Gymnasium env, wrapped or not) is one of PyBullet's robots."""
    try:
        from pybullet_envs_gymnasium.env_bases import MJCFBaseBulletEnv
    except ImportError:
        return False
    return isinstance(env.unwrapped, MJCFBaseBulletEnv)


def robot_position(base) -> np.ndarray:
    """The robot's root in world coordinates: a walker's torso (``body_real_xyz``, updated every step),
    else the base of the robot's first multibody (Reacher's and the pendulum's fixed mount)."""
    robot = base.robot
    if getattr(robot, "body_real_xyz", None) is not None:
        return np.asarray(robot.body_real_xyz, dtype=float)
    part = robot.robot_body or next(iter(robot.parts.values()))
    position, _ = base._p.getBasePositionAndOrientation(part.bodies[part.bodyIndex])
    return np.asarray(position, dtype=float)


def _scenery(part: str) -> bool:
    return part in ("floor", "target", "world", "ground") or part.startswith(("arena", "side"))


TARGET_RGBA = [0.9, 0.1, 0.1, 1.0]  # the colour a task's target is drawn in (Reacher's)


class Camera:
    """Renders one PyBullet env's frames under its ``Framing``; call ``reset()`` after each ``env.reset``.

    Args:
        env: a Gymnasium PyBullet env made with ``render_mode="rgb_array"``.
        size: ``(width, height)`` of the frames in pixels.
        framing: the camera placement (default: the env's entry in ``FRAMINGS``).
    """

    def __init__(self, env, size=(320, 240), framing: Framing | None = None):
        self.base = env.unwrapped
        self.framing = framing or FRAMINGS.get(env.spec.id if env.spec else "", DEFAULT_FRAMING)
        self.width, self.height = size
        self.start: np.ndarray | None = None

    def reset(self) -> None:
        self.start = robot_position(self.base)
        self._highlight_target()

    def _highlight_target(self) -> None:
        """Reacher's target is a dark green dot on a green floor in PyBullet's colours: paint it red."""
        target = getattr(getattr(self.base, "robot", None), "parts", {}).get("target")
        if target is not None:
            target._p.changeVisualShape(target.bodies[target.bodyIndex], target.bodyPartIndex,
                                        rgbaColor=TARGET_RGBA)

    def target(self) -> list[float]:
        if self.start is None:
            self.reset()
        point = robot_position(self.base) if self.framing.follow else self.start.copy()
        point[2] = self.start[2] + self.framing.height  # the horizon stays where it started
        return point.tolist()

    def render(self) -> np.ndarray:
        """The current frame, ``[height, width, 3]`` uint8."""
        return self._capture()[0]

    def robot_share(self) -> float:
        """Share of the current frame's pixels that show the robot (from the renderer's segmentation
        mask; the floor, the arena and the sky are not the robot)."""
        mask = self._capture()[1]
        # the mask holds body + ((link + 1) << 24); the robot's parts name the links that are its body,
        # which leaves out the floor, the arena's walls and the target (parts too, in Reacher's file)
        robot = [part.bodies[part.bodyIndex] + ((part.bodyPartIndex + 1) << 24)
                 for name, part in self.base.robot.parts.items() if not _scenery(name)]
        return float(np.isin(mask, robot).mean())

    def _capture(self) -> tuple[np.ndarray, np.ndarray]:
        import pybullet

        p, f = self.base._p, self.framing
        view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=self.target(), distance=f.distance, yaw=f.yaw, pitch=f.pitch, roll=0, upAxisIndex=2
        )
        projection = p.computeProjectionMatrixFOV(
            fov=60, aspect=self.width / self.height, nearVal=0.01, farVal=100.0
        )
        _, _, pixels, _, mask = p.getCameraImage(
            self.width, self.height, viewMatrix=view, projectionMatrix=projection, renderer=pybullet.ER_TINY_RENDERER,
            flags=pybullet.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
        )
        rgb = np.reshape(np.asarray(pixels, dtype=np.uint8), (self.height, self.width, 4))[:, :, :3]
        return rgb, np.reshape(np.asarray(mask, dtype=np.int64), (self.height, self.width))


def changed_share(frames, tolerance: int = 10) -> float:
    """Share of pixels whose colour changes by more than ``tolerance`` (of 255) at some point in
    ``frames`` (``[T, H, W, 3]``): how much of the picture the motion covers."""
    stack = np.asarray(frames, dtype=np.int16)
    return float(((stack.max(0) - stack.min(0)).max(-1) > tolerance).mean())


def record_episodes(env_id: str, act, path, episodes: int, seed: int, size=(320, 240), max_episode_steps=None) -> int:
    """Play ``episodes`` episodes of ``env_id`` with ``act`` and write them to the MP4 ``path``.

    PyBullet envs are filmed by ``Camera`` (framed on the robot); others by their own ``render()``.
    Returns the number of frames written: per episode, the reset frame and one per step.

    Args:
        env_id: a registered Gymnasium id.
        act: ``observation (np.ndarray) -> action (np.ndarray)``.
        path: the MP4 file to write (its directory is created).
        episodes: episodes to record, seeded ``seed``, ``seed + 1``, ...
        size: ``(width, height)`` in pixels.
        max_episode_steps: episode cap (``None``: the id's own).
    """
    from pathlib import Path

    import gymnasium as gym

    from qtopt_torchrl.envs import check_env_id, quiet_stdout
    from qtopt_torchrl.errors import ConfigError

    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the MP4 writer imageio uses)
    except ImportError:
        raise ConfigError("--video needs imageio and imageio-ffmpeg: pip install -e '.[video]'") from None
    check_env_id(env_id)
    with quiet_stdout():
        env = gym.make(env_id, render_mode="rgb_array", max_episode_steps=max_episode_steps)
    camera = Camera(env, size) if is_pybullet(env) else None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = 0
    fps = env.metadata.get("render_fps", 30)
    try:
        with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1) as writer:
            for episode in range(episodes):
                obs, _ = env.reset(seed=seed + episode)
                if camera is not None:
                    camera.reset()
                done = False
                while True:
                    writer.append_data(camera.render() if camera is not None else env.render())
                    frames += 1
                    if done:
                        break
                    obs, _, terminated, truncated, _ = env.step(act(obs))
                    done = terminated or truncated
    finally:
        env.close()
    return frames
