"""The observation: Taichi kernel against the numpy reference, the view's geometry, outside marking, the pixel
helpers a planner uses, and bad input."""

import math

import numpy as np
import pytest

from agpnet_taichi import SimConfig, SoilSim
from agpnet_taichi.sim.observation import (FRAC_BITS, ObservationConfig, pixel_centres, sampling_frame, view_to_world,
                                           world_to_pixel)

SITE = SimConfig(shape=(300, 300), cell_size=0.05)
"""15 m x 15 m at 5 cm cells: room for the default 128 x 128 view (6.4 m) anywhere near the middle."""
DX = SITE.cell_size


def _pair(cfg: SimConfig, num_envs: int, heights, target=None, storage: str = "ndarray"):
    sims = [SoilSim(cfg, num_envs=num_envs, backend="taichi", arch="cpu", storage=storage),
            SoilSim(cfg, num_envs=num_envs, backend="light")]
    for s in sims:
        s.set_heights(heights)
        if target is not None:
            s.set_target(target)
    return sims


def _random_poses(rng, n: int, cfg: SimConfig) -> np.ndarray:
    w, h = cfg.extent
    return np.stack([rng.uniform(0, w, n), rng.uniform(0, h, n), rng.uniform(-math.pi, math.pi, n)], axis=1)


# ---- (a) the kernel against the numpy reference --------------------------------------------------------------
@pytest.mark.parametrize("obs", [ObservationConfig(), ObservationConfig(view=(48, 80), downsample_log2=2,
                                                                        dh_range=0.123, dozer_row=0.0),
                                 ObservationConfig(view=(7, 5), downsample_log2=0, dozer_row=1.0)])
def test_taichi_matches_numpy(rng, obs):
    b = 6
    heights = rng.normal(0.0, 0.4, (b, *SITE.shape))
    target = rng.normal(0.0, 0.1, (b, *SITE.shape))
    taichi, light = _pair(SITE, b, heights, target)
    poses = _random_poses(rng, b, SITE)
    poses[0] = [0.0, 0.0, 0.3]  # a corner: much of the view outside
    poses[1] = [7.525, 7.5, 0.0]  # on cell borders: ties of floor() resolved the same way on both sides
    a, r = taichi.observe(poses, obs), light.observe(poses, obs)
    assert a.shape == r.shape == (b, *obs.shape) and a.dtype == r.dtype == np.float32
    np.testing.assert_allclose(a, r, rtol=0, atol=1e-6)
    assert np.abs(a[:, 0]).max() > 0.1 and a[0, 1].max() > 0.5


@pytest.mark.parametrize("obs", [ObservationConfig(), ObservationConfig(view=(48, 80), downsample_log2=2,
                                                                        dozer_row=0.0),
                                 ObservationConfig(view=(7, 5), downsample_log2=0, dozer_row=1.0)])
def test_aligned_views_sum_exactly_as_sampled(rng, obs):
    """The integral-image path (views along the site's axes) gives the per-sample path's integers exactly, with
    much of the view outside the site, on cell borders and at the four headings."""
    from agpnet_taichi.sim.observation import _aligned_block_sums, _sampled_block_sums

    site = SimConfig(shape=(60, 90), cell_size=0.05)
    poses = np.array([[x, y, yaw] for yaw in (0.0, math.pi / 2, math.pi, -math.pi / 2)
                      for x, y in ((0.0, 0.0), (2.25, 1.5), (4.5, 3.0), (1.37, 2.91))])
    frame = sampling_frame(poses, obs, site.cell_size)
    assert np.all(np.isin(frame[:, 2:], (-(1 << FRAC_BITS), 0, 1 << FRAC_BITS)))
    clipped = rng.integers(-500, 500, size=(len(poses), *site.shape)).astype(np.int64)
    aligned, sampled = _aligned_block_sums(clipped, frame, obs), _sampled_block_sums(clipped, frame, obs)
    assert np.array_equal(aligned[0], sampled[0]) and np.array_equal(aligned[1], sampled[1])
    assert sampled[1].max() == obs.block ** 2 and sampled[1].min() == 0     # some pixels wholly outside, some in


@pytest.mark.parametrize("backend", ["taichi", "light"])
def test_observe_some_envs_equals_their_rows(rng, backend):
    sim = SoilSim(SITE, num_envs=4, backend=backend, arch="cpu")
    sim.set_heights(rng.normal(0.0, 0.3, (4, *SITE.shape)))
    poses = _random_poses(rng, 4, SITE)
    every = sim.observe(poses)
    assert np.array_equal(sim.observe(poses[[3, 1]], envs=[3, 1]), every[[3, 1]])
    with pytest.raises(ValueError, match="poses"):
        sim.observe(poses, envs=[3, 1])
    with pytest.raises(ValueError, match="envs"):
        sim.observe(poses[:2], envs=[1, 1])


def test_fields_storage_and_repeated_calls_agree(rng):
    heights = rng.normal(0.0, 0.4, (3, *SITE.shape))
    fields = SoilSim(SITE, num_envs=3, backend="taichi", arch="cpu", storage="fields")
    fields.set_heights(heights)
    _, light = _pair(SITE, 3, heights)
    poses = _random_poses(rng, 3, SITE)
    first = fields.observe(poses, ObservationConfig())
    np.testing.assert_allclose(first, light.observe(poses, ObservationConfig()), rtol=0, atol=1e-6)
    assert np.array_equal(first, fields.observe(poses, ObservationConfig()))


# ---- (b) geometry: a narrow pile at a known offset from the dozer ------------------------------------------
AHEAD, RIGHT = 2.2, 1.0
"""The pile's offset from the dozer (m): with the default view (dozer at view (96, 64)) and 5 cm cells it is at
view (52, 84), the centre of down-sampled pixel (6, 10)."""
PILE_PIXEL = 6 * 16 + 10


@pytest.mark.parametrize("backend", ["taichi", "light"])
def test_pile_appears_at_the_expected_pixel(backend):
    yaws = np.radians([0.0, 30.0, 90.0, 180.0, -135.0])
    b = len(yaws)
    obs = ObservationConfig()
    poses = np.stack([np.full(b, 7.31), np.full(b, 7.67), yaws], axis=1)
    f = np.stack([np.cos(yaws), np.sin(yaws)], axis=1)
    right = np.stack([np.sin(yaws), -np.cos(yaws)], axis=1)
    pile = poses[:, :2] + AHEAD * f + RIGHT * right
    heights = np.zeros((b, *SITE.shape))
    for k, (x, y) in enumerate(pile):
        i, j = int(y // DX), int(x // DX)
        heights[k, i - 1: i + 2, j - 1: j + 2] = 0.3  # 3 x 3 cells: every rotation samples it
    sim = SoilSim(SITE, num_envs=b, backend=backend, arch="cpu")
    sim.set_heights(heights)
    out = sim.observe(poses, obs)
    assert np.array_equal(world_to_pixel(poses, pile, obs, DX), np.full(b, PILE_PIXEL))
    flat = out[:, 0].reshape(b, -1)
    assert np.array_equal(flat.argmax(axis=1), np.full(b, PILE_PIXEL))
    # All the pile, and nothing else, is in that pixel: 9 cells of 0.3 m / 0.5 m, about one sample per cell.
    assert np.count_nonzero(flat) == b
    assert np.allclose(flat[:, PILE_PIXEL] * 64 / 0.6, 9, atol=3)
    assert not out[:, 1].any()
    # And the pixel's centre is the offset itself.
    np.testing.assert_allclose(pixel_centres(poses, np.full(b, PILE_PIXEL), obs, DX), pile, atol=1e-12)


def test_view_convention_in_numbers():
    """Facing +x, one row up is dx along +x and one column right is dx along -y; facing +y, right is +x."""
    obs = ObservationConfig()
    poses = np.array([[5.0, 6.0, 0.0], [5.0, 6.0, math.pi / 2]])
    r0, c0 = obs.dozer_view
    assert (r0, c0) == (96.0, 64.0)
    pts = view_to_world(poses, np.array([[r0, r0 - 1, r0]] * 2), np.array([[c0, c0, c0 + 1]] * 2), obs, DX)
    np.testing.assert_allclose(pts[0], [[5, 6], [5 + DX, 6], [5, 6 - DX]], atol=1e-12)
    np.testing.assert_allclose(pts[1], [[5, 6], [5, 6 + DX], [5 + DX, 6]], atol=1e-12)
    # Pixel 0 is the top-left block: farthest ahead, on the dozer's left.
    np.testing.assert_allclose(pixel_centres(poses[:1], [0], obs, DX), [[5 + 92 * DX, 6 + 60 * DX]], atol=1e-12)
    # The dozer is on the top-left corner of pixel (12, 8).
    assert world_to_pixel(poses, poses[:, :2], obs, DX).tolist() == [12 * 16 + 8] * 2


# ---- (c) cells outside the site ------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["taichi", "light"])
def test_corner_facing_out_sees_outside(backend):
    obs = ObservationConfig()
    sim = SoilSim(SITE, num_envs=2, backend=backend, arch="cpu")
    sim.set_heights(np.full(SITE.shape, 0.2))
    # Env 0 faces -x from near the corner (0, 0); sample rows a < 96 are at x < 0 and columns b < 63 at y < 0.
    # Env 1 faces diagonally out of the corner.
    poses = np.array([[0.02, 0.03, math.pi], [0.013, 0.021, math.radians(-135)]])
    out = sim.observe(poses, obs)
    expected = np.zeros((16, 16))
    expected[:12] = 1
    expected[12:, :7] = 1
    expected[12:, 7] = 7 / 8
    np.testing.assert_allclose(out[0, 1], expected, atol=1e-7)
    np.testing.assert_allclose(out[0, 0], (1 - expected) * 0.4, atol=1e-6)
    # Env 1: the fraction of each pixel's sample centres (in float64) that lie outside the site.
    a, b = np.meshgrid(np.arange(128) + 0.5, np.arange(128) + 0.5, indexing="ij")
    xy = view_to_world(poses[1:], a[None], b[None], obs, DX)[0]
    w, h = SITE.extent
    outside = ~((xy[..., 0] >= 0) & (xy[..., 0] < w) & (xy[..., 1] >= 0) & (xy[..., 1] < h))
    frac = outside.reshape(16, 8, 16, 8).mean(axis=(1, 3))
    np.testing.assert_allclose(out[1, 1], frac, atol=1e-7)
    assert (out[1, 1] == 1).sum() > 100 and (out[1, 1] == 0).sum() > 10
    np.testing.assert_allclose(out[1, 0], (1 - frac) * 0.4, atol=1e-6)


# ---- (d) pixel helpers ---------------------------------------------------------------------------------
@pytest.mark.parametrize("obs", [ObservationConfig(), ObservationConfig(view=(40, 24), downsample_log2=1,
                                                                        dozer_row=0.3)])
def test_pixel_centres_round_trip(rng, obs):
    poses = _random_poses(rng, 7, SITE)
    every = np.tile(np.arange(obs.pixels), (7, 1))
    centres = pixel_centres(poses, every, obs, DX)
    assert centres.shape == (7, obs.pixels, 2)
    assert np.array_equal(world_to_pixel(poses, centres, obs, DX), every)
    one = rng.integers(0, obs.pixels, 7)
    assert np.array_equal(world_to_pixel(poses, pixel_centres(poses, one, obs, DX), obs, DX), one)
    # Points just beyond the view's four sides are outside it.
    m, n = obs.view
    rows = np.array([[-0.01, m + 0.01, m / 2, m / 2]] * 7)
    cols = np.array([[n / 2, n / 2, -0.01, n + 0.01]] * 7)
    assert np.all(world_to_pixel(poses, view_to_world(poses, rows, cols, obs, DX), obs, DX) == -1)


def test_sampling_frame_is_view_to_world(rng):
    """The kernel's fixed-point sample centres are the documented geometry's (a + 0.5, b + 0.5)."""
    obs = ObservationConfig(view=(64, 32), downsample_log2=2, dozer_row=0.6)
    poses = _random_poses(rng, 5, SITE)
    frame = sampling_frame(poses, obs, DX).astype(np.float64) / 2.0**FRAC_BITS
    a, b = np.meshgrid(np.arange(64), np.arange(32), indexing="ij")
    fixed = np.stack([frame[:, None, None, 0] + a * frame[:, None, None, 2] + b * frame[:, None, None, 4],
                      frame[:, None, None, 1] + a * frame[:, None, None, 3] + b * frame[:, None, None, 5]], -1)
    exact = view_to_world(poses, a[None] + 0.5, b[None] + 0.5, obs, DX) / DX
    np.testing.assert_allclose(fixed, exact, rtol=0, atol=1e-7)


# ---- (e) bad input, dtype, shape, no NaN ---------------------------------------------------------------
@pytest.mark.parametrize("kw, field", [
    (dict(view=(100, 128)), "view"), (dict(view=(128,)), "view"), (dict(view=(0, 0), downsample_log2=0), "view"),
    (dict(view=(128.0, 128)), "view"), (dict(downsample_log2=7), "downsample_log2"),
    (dict(downsample_log2=-1), "downsample_log2"), (dict(downsample_log2=2.0), "downsample_log2"),
    (dict(dh_range=0.0), "dh_range"), (dict(dh_range=float("nan")), "dh_range"),
    (dict(dozer_row=1.5), "dozer_row"), (dict(dozer_row=float("inf")), "dozer_row")])
def test_bad_config_names_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        ObservationConfig(**kw)


def test_config_shape_and_pixels():
    obs = ObservationConfig(view=[64, 96], downsample_log2=5)
    assert obs.view == (64, 96) and obs.shape == (2, 2, 3) and obs.pixels == 6
    assert ObservationConfig().shape == (2, 16, 16) and ObservationConfig().pixels == 256
    with pytest.raises(ValueError, match="pixel_index"):
        pixel_centres(np.zeros((1, 3)), [256], ObservationConfig(), DX)
    with pytest.raises(ValueError, match="pixel_index"):
        pixel_centres(np.zeros((1, 3)), [-1], ObservationConfig(), DX)


@pytest.mark.parametrize("backend", ["taichi", "light"])
def test_bad_observe_input_raises(backend):
    sim = SoilSim(SITE, num_envs=2, backend=backend, arch="cpu")
    for poses in ([1.0, 2.0], np.zeros((3, 3)), [float("nan"), 1.0, 0.0], [-1.0, 1.0, 0.0], [1.0, 16.0, 0.0]):
        with pytest.raises(ValueError, match="poses"):
            sim.observe(poses, ObservationConfig())
    with pytest.raises(ValueError, match="config"):
        sim.observe([1.0, 1.0, 0.0], {"view": (128, 128)})
    with pytest.raises(ValueError, match="dh_range"):
        sim.observe([1.0, 1.0, 0.0], ObservationConfig(dh_range=1e-7))
    with pytest.raises(ValueError, match="dh_range"):
        sim.observe([1.0, 1.0, 0.0], ObservationConfig(dh_range=1e300))


@pytest.mark.parametrize("backend", ["taichi", "light"])
def test_output_dtype_shape_range_and_no_nan(rng, backend):
    cfg = SimConfig(shape=(40, 50), cell_size=0.05)
    sim = SoilSim(cfg, num_envs=3, backend=backend, arch="cpu")
    extreme = 2**30 * cfg.quantum
    sim.set_heights(rng.choice([-extreme, extreme, 0.0, 1e-5], size=(3, *cfg.shape)))
    sim.set_target(rng.choice([-extreme, extreme, 0.0], size=(3, *cfg.shape)))
    obs = ObservationConfig(view=(64, 32), downsample_log2=2)
    out = sim.observe(_random_poses(rng, 3, cfg), obs)
    assert out.dtype == np.float32 and out.shape == (3, *obs.shape)
    assert np.all(np.isfinite(out))
    assert np.all(np.abs(out[:, 0]) <= 1) and np.all((out[:, 1] >= 0) & (out[:, 1] <= 1))
    single = sim.observe([1.0, 1.0, 0.5], obs)  # one pose for every env
    assert single.shape == (3, *obs.shape) and np.all(np.isfinite(single))
