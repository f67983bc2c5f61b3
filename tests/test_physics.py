"""The Taichi backend against physical references: angle of repose, stability, SAE J1265, windrows."""

import math

import numpy as np
import pytest

from agpnet_taichi import SimConfig, SoilSim

from .conftest import small_config


def flank_slope_deg(profile: np.ndarray, spacing: float) -> float:
    """Slope (deg) of a line fitted to the part of a flank between 20 % and 80 % of its top."""
    top = profile.max()
    k = np.flatnonzero((profile > 0.2 * top) & (profile < 0.8 * top))
    assert len(k) >= 4, "flank too short to measure"
    return math.degrees(math.atan(-np.polyfit(k * spacing, profile[k], 1)[0]))


@pytest.mark.parametrize("repose", [30.0, 34.0])
def test_column_settles_into_cone_at_repose(repose):
    cfg = SimConfig(shape=(81, 81), cell_size=0.01, repose_angle_deg=repose)
    sim = SoilSim(cfg, arch="cpu")
    h = np.zeros(cfg.shape)
    h[38:43, 38:43] = 0.5
    sim.set_heights(h)
    before = sim.total_quanta()
    sweeps = sim.settle(max_sweeps=20_000)
    assert 0 < sweeps < 20_000
    assert np.array_equal(sim.total_quanta(), before)
    assert sim.settle(max_sweeps=100) == 0  # stable: a second settle moves nothing
    h = sim.heights()[0]
    c = 40
    axes = [h[c, c:], h[c, c::-1], h[c:, c], h[c::-1, c]]
    diagonals = [np.array([h[c + s * k, c + t * k] for k in range(40)]) for s in (1, -1) for t in (1, -1)]
    for profile in axes:
        assert flank_slope_deg(profile, cfg.cell_size) == pytest.approx(repose, abs=1.5)
    for profile in diagonals:
        assert flank_slope_deg(profile, cfg.cell_size * math.sqrt(2)) == pytest.approx(repose, abs=1.5)
    assert sim.max_slope()[0] < repose + 3


def test_gentle_gaussian_pile_does_not_move():
    cfg = small_config()
    sim = SoilSim(cfg, arch="cpu")
    # sigma 0.1 m, peak slope of a Gaussian is A / (sigma sqrt(e)): keep it well under tan(32 deg).
    volume = 2 * math.pi * 0.1**2 * 0.05
    sim.deposit_piles([[0.3, 0.3]], np.eye(2) * 0.1**2, [volume])
    assert sim.max_slope()[0] < cfg.repose_angle_deg - 5
    before = sim.heights()
    assert sim.settle(max_sweeps=500) == 0
    assert np.array_equal(sim.heights(), before)


@pytest.fixture(scope="module")
def long_push():
    """A full-size small dozer pushes 9 m through a flat 0.15 m layer, well past its blade's capacity."""
    cfg = SimConfig.small_dozer(shape=(128, 280), settle_sweeps_after_leg=0)
    sim = SoilSim(cfg, arch="cpu")
    layer = 0.15
    sim.set_heights(np.full(cfg.shape, layer))
    before = sim.total_quanta()
    result = sim.drive([0.3, 3.2, 0.0], [9.3, 3.2, 0.0])
    return cfg, sim, layer, result, before


def test_push_conserves_mass_and_spills(long_push):
    cfg, sim, layer, result, before = long_push
    assert np.array_equal(sim.total_quanta(), before)
    assert result.spilled_volume[0] > 0  # past capacity, the blade spills
    assert result.duration[0] > 9.0 / cfg.machine.forward_speed  # loaded, it is slower than empty


def test_push_load_at_capacity_matches_sae_j1265(long_push):
    cfg, sim, layer, _, _ = long_push
    m, dx = cfg.machine, cfg.cell_size
    h = sim.heights()[0]
    blade_col = int((9.3 + m.blade_offset) / dx)
    centre_row = int(3.2 / dx)
    # The load: soil above the layer ahead of the blade, across the blade and the flanks it drags along.
    half = cfg.load_half_width
    rows = slice(centre_row - int(half / dx), centre_row + int(half / dx) + 1)
    load = np.clip(h[rows, blade_col - 1:] - layer, 0, None).sum() * dx**2
    assert load == pytest.approx(m.blade.j1265_capacity, rel=0.15)


def test_push_leaves_windrows_beyond_blade_ends(long_push):
    cfg, sim, layer, _, _ = long_push
    m, dx = cfg.machine, cfg.cell_size
    h = sim.heights()[0]
    centre_row = int(3.2 / dx)
    cols = slice(int(3.0 / dx), int(8.0 / dx))  # behind the blade's end position, past its start
    end = int(m.blade.width / 2 / dx)
    for side in (-1, 1):
        outside = h[centre_row + side * (end + 1): centre_row + side * (end + 12): side, cols]
        assert outside.max(axis=0).mean() > layer + 0.05  # a ridge above the layer all along
    graded = h[centre_row - end + 2: centre_row + end - 1, int(3.0 / dx): int(4.0 / dx)]
    assert np.median(graded) < 0.5 * layer  # before capacity the blade cut down to grade


def test_dumper_drop_lands_as_a_cone_at_repose():
    cfg = SimConfig(shape=(81, 81), cell_size=0.01, repose_angle_deg=32.0)
    sim = SoilSim(cfg, arch="cpu")
    volume = 2e-3  # a cone of 0.145 m radius at 32 deg
    added = sim.drop(0.4, 0.4, volume, height=0.3, radius=0.02, parcels=64, seed=3)
    assert added[0] == pytest.approx(volume, abs=cfg.quantum_volume)
    assert sim.get_state()["particle_quanta"].sum() == 0  # every parcel has landed
    sim.settle(max_sweeps=20_000)
    h = sim.heights()[0]
    ys, xs = np.mgrid[: cfg.shape[0], : cfg.shape[1]]
    centre = ((xs + 0.5) * h).sum() / h.sum() * cfg.cell_size, ((ys + 0.5) * h).sum() / h.sum() * cfg.cell_size
    assert centre == pytest.approx((0.4, 0.4), abs=cfg.cell_size)
    peak = np.unravel_index(np.argmax(h), h.shape)
    assert flank_slope_deg(h[peak[0], peak[1]:], cfg.cell_size) == pytest.approx(32.0, abs=1.5)
    assert flank_slope_deg(h[peak[0]:, peak[1]], cfg.cell_size) == pytest.approx(32.0, abs=1.5)


@pytest.mark.parametrize("yaw_deg", [30.0, 45.0, 120.0])
def test_turned_push_grades_its_strip_and_carries_the_load(yaw_deg):
    """Off the grid's axes the blade sweeps every cell once: the strip behind it is at grade, the load ahead."""
    cfg = SimConfig.small_dozer(shape=(200, 200))
    sim = SoilSim(cfg, arch="cpu")
    layer, yaw = 0.1, math.radians(yaw_deg)
    sim.set_heights(np.full(cfg.shape, layer))
    heading = np.array([math.cos(yaw), math.sin(yaw)])
    start = np.array([5.0, 5.0]) - 2.5 * heading  # centred on the site
    before = sim.total_quanta()
    sim.drive([*start, yaw], [*(start + 4.0 * heading), yaw])
    assert np.array_equal(sim.total_quanta(), before)
    h = sim.heights()[0]
    m, dx = cfg.machine, cfg.cell_size
    ys, xs = (np.mgrid[: cfg.shape[0], : cfg.shape[1]] + 0.5) * dx
    edge0 = start + m.blade_offset * heading
    ahead = (xs - edge0[0]) * heading[0] + (ys - edge0[1]) * heading[1]
    side = -(xs - edge0[0]) * heading[1] + (ys - edge0[1]) * heading[0]
    strip = (np.abs(side) < m.blade.width / 2 - 2 * dx) & (ahead > 2 * dx) & (ahead < 4.0 - 1.0)
    assert np.median(h[strip]) < 0.1 * layer
    front = (np.abs(side) < m.blade.width / 2) & (ahead > 4.0) & (ahead < 4.0 + cfg.load_length)
    assert h[front].max() > 3 * layer
