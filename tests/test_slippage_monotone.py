"""The slippage is monotone (``kernels.slippage``): after a sweep no cell passes a cell it traded with, and the
transfers are whole quanta that add up exactly. The transfers are rebuilt from the rates and shares the kernels
stored for the sweep, and must reproduce the kernels' heights."""

import numpy as np
import pytest

from agpnet_taichi import SimConfig, SoilSim
from agpnet_taichi.kernels.slippage import SHARE_BITS
from agpnet_taichi.kernels.types import BLADE, LOAD

CFG = SimConfig.small_dozer(shape=(40, 56))
NEIGHBOURS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]


def _sweep(sim: SoilSim, wall: np.ndarray, window: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """One sweep of the Taichi backend: (heights before, after, transfers), the transfers per direction
    (di, dj) as t[b, i, j] quanta from (i, j) to (i + di, j + dj)."""
    impl = sim._impl
    impl.wall.from_numpy(wall)
    before = impl.h.to_numpy()
    impl.settle(1, window)                                        # one sweep, every cell of the window
    after = impl.h.to_numpy()
    rate, share = impl.rate.to_numpy(), impl.share.to_numpy().astype(np.int64)
    ta, td = impl.thresholds
    nb, nrow, ncol = before.shape
    inside = np.zeros(before.shape, bool)
    for b, (i0, i1, j0, j1) in enumerate(window):
        inside[b, i0:i1, j0:j1] = True
    pad = ((0, 0), (1, 1), (1, 1))
    hp, wp, sp, ip = (np.pad(x, pad) for x in (before, wall, share, inside))
    flows = {}
    for di, dj in NEIGHBOURS:
        nbr = (slice(None), slice(1 + di, 1 + di + nrow), slice(1 + dj, 1 + dj + ncol))
        open_pair = inside & ip[nbr] & (wall == wp[nbr]) & (wall != BLADE)
        e = np.where(open_pair, np.maximum(before - hp[nbr] - (td if di and dj else ta), 0), 0)
        q = np.floor(e.astype(np.float32) * rate).astype(np.int64)
        flows[di, dj] = (q * sp[nbr]) >> SHARE_BITS
    return before, after, flows


def _check(before: np.ndarray, after: np.ndarray, flows: dict) -> int:
    """Assert that the transfers give the kernels' heights and that no pair that traded crossed; the quanta
    moved."""
    nrow, ncol = before.shape[1:]
    delta = np.zeros(before.shape, np.int64)
    pad = ((0, 0), (1, 1), (1, 1))
    for (di, dj), t in flows.items():
        assert (t >= 0).all()
        delta -= t
        delta += np.pad(t, pad)[:, 1 - di:1 - di + nrow, 1 - dj:1 - dj + ncol]   # what (i - di, j - dj) gave
        ap = np.pad(after, pad, constant_values=np.iinfo(np.int32).min)
        receiver = ap[:, 1 + di:1 + di + nrow, 1 + dj:1 + dj + ncol]
        assert (after[t > 0] >= receiver[t > 0]).all(), f"a receiver passed its donor along {(di, dj)}"
    assert np.array_equal(before + delta, after)
    return int(sum(t.sum() for t in flows.values()))


def test_one_cell_pit_fills_to_at_most_the_ground():
    """A 10 cm pit in 10 cm ground: the plain rule's 8 donors each gave half their excess, a spike of 25 cm."""
    cfg = SimConfig.small_dozer(shape=(9, 9))
    sim = SoilSim(cfg, arch="cpu")
    h = np.full(cfg.shape, 0.1)
    h[4, 4] = 0.0
    sim.set_heights(h)
    ground = int(sim._impl.h.to_numpy().max())
    before, after, flows = _sweep(sim, np.zeros((1, *cfg.shape), np.uint8), sim._impl.full_window)
    assert _check(before, after, flows) > 0
    assert 0 < after[0, 4, 4] <= ground
    sim.settle(max_sweeps=100)
    settled = sim._impl.h.to_numpy()
    assert settled.max() <= ground and settled[0, 4, 4] < ground
    assert settled.sum() == before.sum()


@pytest.mark.parametrize("seed", range(3))
def test_rough_fields_with_masks_and_windows_stay_monotone(seed):
    """Rough random ground (most cells steeper than repose towards some neighbour), random BLADE / LOAD masks
    and per-env windows (down to a single row), a few sweeps: every sweep monotone, mass exact."""
    rng = np.random.default_rng(seed)
    nb = 3
    sim = SoilSim(CFG, num_envs=nb, arch="cpu")
    ta = sim._impl.thresholds[0]
    q0 = rng.integers(0, 30 * ta, size=(nb, *CFG.shape)).astype(np.int32)
    q0[1, 10:14, 20:24] += 200 * ta                                           # a column
    sim._impl.set_quanta(q0, np.arange(nb))
    wall = rng.choice(np.array([0, 0, 0, 0, BLADE, LOAD], np.uint8), size=q0.shape)
    window = np.array([[0, CFG.shape[0], 0, CFG.shape[1]], [3, 37, 5, 50], [17, 18, 0, 30]], np.int32)
    moved = 0
    for _ in range(4):
        before, after, flows = _sweep(sim, wall, window)
        moved += _check(before, after, flows)
        outside = np.ones(q0.shape, bool)
        for b, (i0, i1, j0, j1) in enumerate(window):
            outside[b, i0:i1, j0:j1] = False
        assert np.array_equal(after[outside], before[outside])
    assert moved > 0
    assert np.array_equal(sim._impl.h.to_numpy().sum(axis=(1, 2)), q0.sum(axis=(1, 2), dtype=np.int64))


def test_column_collapse_is_monotone_every_sweep():
    """A tall column (200 repose rises) falls through many sweeps in which the caps bind; each stays monotone,
    and the settle ends (sum h^2 falls with every sweep that moves soil)."""
    sim = SoilSim(CFG, arch="cpu")
    ta = sim._impl.thresholds[0]
    q0 = np.zeros((1, *CFG.shape), np.int32)
    q0[0, 18:22, 26:30] = 200 * ta
    sim._impl.set_quanta(q0, np.arange(1))
    wall, window = np.zeros(q0.shape, np.uint8), sim._impl.full_window
    energy = int((q0.astype(np.int64) ** 2).sum())
    for _ in range(40):
        before, after, flows = _sweep(sim, wall, window)
        if _check(before, after, flows) == 0:
            break
        now = int((after.astype(np.int64) ** 2).sum())
        assert now < energy
        energy = now
    assert sim.settle(max_sweeps=5000) < 5000
