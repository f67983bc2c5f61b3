"""Noisy localization and noisy height maps: seeded, configurable, and doing what they say."""

import numpy as np
import pytest

from agpnet_taichi.env import EnvConfig, GradingEnv, GradingVectorEnv
from agpnet_taichi.env.uncertainty import HeightNoise, PoseNoise, VectorHeightNoise, VectorPoseNoise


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
    with pytest.raises(ValueError, match=r"hole_rate must be in \[0, 1\)"):
        VectorHeightNoise(GradingVectorEnv(2, "init", backend="light"), hole_rate=1.0)
    with pytest.raises(ValueError, match="sigma_yaw_deg"):
        VectorPoseNoise(GradingVectorEnv(2, "init", backend="light"), sigma_yaw_deg=float("nan"))
    with pytest.raises(ValueError, match="GradingVectorEnv"):
        VectorPoseNoise(GradingEnv("init", backend="light"))


@pytest.mark.parametrize("wrap, vector_wrap", [
    (lambda e: PoseNoise(e, sigma_xy=0.2, sigma_yaw_deg=4.0), lambda v: VectorPoseNoise(v, 0.2, 4.0)),
    (lambda e: HeightNoise(e, sigma=0.02, hole_rate=0.1), lambda v: VectorHeightNoise(v, 0.02, 0.1)),
])
def test_vector_wrappers_equal_single_ones_env_by_env(wrap, vector_wrap):
    """Env i of a wrapped vector env reset with seed S sees, and gets, what the wrapped single env reset with seed
    S + i does: the same noise from a generator of its own."""
    config, seed, b = EnvConfig(max_actions=10), 4, 3
    venv = vector_wrap(GradingVectorEnv(b, "init", config, backend="light"))
    singles = [wrap(GradingEnv("init", config, backend="light")) for _ in range(b)]
    obs, _ = venv.reset(seed=seed)
    for i, e in enumerate(singles):
        assert np.array_equal(obs[i], e.reset(seed=seed + i)[0])
    rows, cols = config.observation.pixel_grid
    action = np.array([(rows // 2 - 3) * cols + cols // 2, (rows // 2) * cols + cols // 2])  # ahead, then back
    for _ in range(3):
        obs, rewards, terminated, truncated, _ = venv.step(np.tile(action, (b, 1)))
        for i, e in enumerate(singles):
            o, r, te, tr, _ = e.step(action)
            assert np.array_equal(obs[i], o) and r == rewards[i] and te == terminated[i] and tr == truncated[i]
