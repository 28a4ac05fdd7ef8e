"""Videos show the robot: over an episode a good share of the picture changes (Reacher, HalfCheetah)."""
import numpy as np
import pytest

from qtopt_torchrl.video import changed_share, record_episodes


def _frames(path):
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    width, height = next(reader)["size"]
    return np.stack([np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader])


@pytest.mark.parametrize("env_id, share", [("ReacherBulletEnv-v0", 0.15), ("HalfCheetahBulletEnv-v0", 0.25)])
def test_the_motion_fills_the_frame(tmp_path, env_id, share):
    """Random actions for 100 steps, read back from the MP4. PyBullet's own camera (3 m from the origin)
    changed 28 of 76,800 pixels over a Reacher episode: the arm was a speck."""
    rng = np.random.default_rng(0)
    path = tmp_path / "episode.mp4"
    written = record_episodes(env_id, lambda obs: rng.uniform(-1, 1, 6 if "Cheetah" in env_id else 2), path,
                              episodes=1, seed=0, size=(160, 120), max_episode_steps=100)
    frames = _frames(path)
    assert written == len(frames) == 101 and frames.shape[1:] == (120, 160, 3)
    measured = changed_share(frames)
    print(f"{env_id}: {measured:.1%} of the pixels change over the episode")
    assert measured > share


@pytest.mark.parametrize("env_id", ["ReacherBulletEnv-v0", "HalfCheetahBulletEnv-v0"])
def test_the_robot_is_framed_closer_than_pybullets_own_camera(env_id):
    """The robot's share of the picture (segmentation mask), over 30 random-action steps, is several
    times what PyBullet's own render() camera gives (Reacher: 0.02% there)."""
    import gymnasium as gym

    from qtopt_torchrl.envs import _register_pybullet
    from qtopt_torchrl.video import PYBULLET_FRAMING, Camera

    _register_pybullet()
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    ours, theirs = Camera(env, (160, 120)), Camera(env, (160, 120), PYBULLET_FRAMING)
    ours.reset(), theirs.reset()
    rng = np.random.default_rng(0)
    shares = []
    for _ in range(30):
        env.step(rng.uniform(-1, 1, env.action_space.shape))
        shares.append((ours.robot_share(), theirs.robot_share()))
    env.close()
    mine, pybullet = np.mean(shares, 0)
    print(f"{env_id}: the robot covers {mine:.2%} of the frame ({pybullet:.2%} with PyBullet's camera)")
    assert mine > 3 * pybullet and mine > 0.005


def test_reachers_target_stands_out_from_the_floor():
    # PyBullet draws Reacher's target dark green on a green floor; the recorder paints it red, so a frame shows it.
    import gymnasium as gym

    from qtopt_torchrl.envs import _register_pybullet
    from qtopt_torchrl.video import Camera

    _register_pybullet()
    env = gym.make("ReacherBulletEnv-v0", render_mode="rgb_array")
    env.reset(seed=0)
    camera = Camera(env, (160, 120))
    camera.reset()
    frame = camera.render().astype(int)
    env.close()
    red = (frame[..., 0] > 150) & (frame[..., 1] < 80) & (frame[..., 2] < 80)
    assert red.sum() >= 4, red.sum()
