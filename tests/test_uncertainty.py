"""Noisy localization and noisy height maps: seeded, configurable, and doing what they say."""

import numpy as np
import pytest

from agpnet_taichi.env import EnvConfig, GradingEnv
from agpnet_taichi.uncertainty import HeightNoise, PoseNoise


def env():
    return GradingEnv("init", EnvConfig(max_actions=4), arch="cpu")


def test_pose_noise_moves_the_view_not_the_machine():
    clean, noisy = env(), PoseNoise(env(), sigma_xy=0.3, sigma_yaw_deg=5.0, seed=0)
    o_clean, _ = clean.reset(seed=2)
    o_noisy, _ = noisy.reset(seed=2)
    assert not np.array_equal(o_clean, o_noisy)  # cropped elsewhere
    assert np.array_equal(clean.unwrapped.core.pose, noisy.unwrapped.core.pose)  # the machine is where it was
    rows, cols = clean.config.observation.pixel_grid
    action = np.array([(rows // 2) * cols + cols // 2, (rows // 2 + 2) * cols + cols // 2 - 2])  # in the site
    _, _, _, _, i_clean = clean.step(action)
    _, _, _, _, i_noisy = noisy.step(action)
    assert not np.allclose(i_clean["trajectory"][-1], i_noisy["trajectory"][-1])  # the legs went elsewhere
    assert np.allclose(i_clean["trajectory"][0], i_noisy["trajectory"][0])  # from the same true start


def test_wrappers_are_seeded():
    for wrap in (lambda e: PoseNoise(e, seed=1), lambda e: HeightNoise(e, sigma=0.02, hole_rate=0.1, seed=1)):
        a, b = wrap(env()), wrap(env())
        oa, _ = a.reset(seed=7)
        ob, _ = b.reset(seed=7)
        assert np.array_equal(oa, ob)
        assert np.array_equal(a.step(np.array([3, 9]))[0], b.step(np.array([3, 9]))[0])


def test_height_noise_statistics_and_holes():
    base = env()
    clean, _ = base.reset(seed=3)
    noisy_env = HeightNoise(env(), sigma=0.02, hole_rate=0.25, seed=5)
    noisy, _ = noisy_env.reset(seed=3)
    assert noisy.dtype == np.float32 and noisy.shape == clean.shape and np.all(np.isfinite(noisy))
    assert np.array_equal(noisy[1], clean[1])  # the outside-site channel is untouched
    holes = noisy[0] == 0.0
    assert 0.15 < holes.mean() < 0.35
    interior = ~holes & (np.abs(clean[0]) < 0.9)
    residual = (noisy[0] - clean[0])[interior] * base.config.observation.dh_range
    assert residual.std() == pytest.approx(0.02, rel=0.25)


def test_bad_parameters():
    with pytest.raises(ValueError, match="sigma_xy"):
        PoseNoise(env(), sigma_xy=-1.0)
    with pytest.raises(ValueError, match="hole_rate"):
        HeightNoise(env(), hole_rate=1.5)
