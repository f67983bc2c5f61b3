"""The slippage visits only the rows with a change nearby (``kernels.slippage``'s activity bands): the result must
equal, bit for bit, sweeping every cell of the window every time (the plain scheme), for settles, pushes and dumps
alike."""

import numpy as np
import pytest

from agpnet_taichi import SimConfig, SoilSim
from agpnet_taichi.kernels import slippage

CFG = SimConfig.small_dozer(shape=(72, 100))


def _run(every_row: bool, monkeypatch) -> tuple[np.ndarray, int]:
    sim = SoilSim(CFG, num_envs=3, backend="taichi", arch="cpu")
    impl = sim._impl
    if every_row:
        monkeypatch.setattr(impl, "_since", lambda fresh, sweep: slippage.ALL_AWAKE)
    rng = np.random.default_rng(4)
    h = rng.integers(0, 3, size=(3, *CFG.shape)) * 0.01         # rough ground, steeper than repose here and there
    h[1, 30:34, 40:44] += 0.4                                     # a column in env 1
    sim.set_heights(h)
    sim.deposit_piles([[2.0, 1.8], [3.5, 1.2]], np.eye(2) * 0.05, [0.08, 0.05], envs=[0, 2])
    sweeps = sim.settle(max_sweeps=3000, envs=[0, 1])            # env 2 stays as it is
    sim.drive([0.8, 1.8, 0.0], [4.2, 1.8, 0.3])                   # sub-step sweeps in a moving window, walls
    sim.drop(2.5, 2.5, 0.02, envs=[1])                             # a settle in a window round the drop
    return sim.heights(), sweeps


def test_active_rows_equal_sweeping_every_cell(monkeypatch):
    active, n_active = _run(False, monkeypatch)
    plain, n_plain = _run(True, monkeypatch)
    assert n_active == n_plain > 0
    assert np.array_equal(active, plain)


@pytest.mark.parametrize("sweeps", [1, 2, 5])
def test_short_sequences_and_odd_counts_equal_the_plain_scheme(sweeps, monkeypatch):
    """A settle capped at a few sweeps (pairs and a last single sweep) stops at the same heights."""
    results = []
    for every_row in (False, True):
        sim = SoilSim(CFG, num_envs=1, backend="taichi", arch="cpu")
        if every_row:
            monkeypatch.setattr(sim._impl, "_since", lambda fresh, sweep: slippage.ALL_AWAKE)
        h = np.zeros(CFG.shape)
        h[20:23, 10:13] = 0.3
        h[50:52, 80:90] = 0.2
        sim.set_heights(h)
        for _ in range(3):
            sim.settle(max_sweeps=sweeps)
        # new heights under the rates, shares and other buffer the last settle left: a settle starts from its
        # steep cells (slippage.start_pass), not from a sweep of every cell
        sim.set_heights(np.flipud(sim.heights()) + np.fliplr(h))
        sim.settle(max_sweeps=sweeps)
        results.append(sim.heights())
    assert np.array_equal(*results)


@pytest.mark.parametrize("storage", ["ndarray", "fields"])
@pytest.mark.parametrize("sweeps", [8, 6, 3])
def test_substeps_opening_on_changes_equal_sweeping_the_whole_window(storage, sweeps, monkeypatch):
    """A leg's sub-steps after the first open with a sweep of the cells near the changes only (the heights the
    blade and the parcels changed, the marks and the window's border where they changed at a steep cell, and the
    last sweep's changes): diagonal, reversed
    and short legs (envs whose leg ends early) and legs clipped by the site's border, with piles that spill,
    give the heights, parcels and leg results of sweeping the whole window (an odd count always does)."""
    from agpnet_taichi.sim.backends import taichi_backend

    cfg = SimConfig.small_dozer(shape=(72, 100), slip_sweeps_per_substep=sweeps)
    legs = [([[0.6, 0.6, 0.6], [4.5, 1.8, np.pi], [2.5, 0.15, np.pi / 2]],
             [[3.6, 2.7, 0.6], [1.0, 1.6, np.pi], [2.5, 1.2, np.pi / 2]]),
            ([[3.6, 2.7, -2.2], [1.0, 1.6, -0.4], [2.5, 1.2, 0.1]],
             [[1.2, 0.5, -2.2], [3.0, 0.3, -0.4], [4.9, 1.4, 0.1]])]
    results = []
    for opens_on_changes in (True, False):
        monkeypatch.setattr(taichi_backend, "SUBSTEP_OPENS_ON_CHANGES", opens_on_changes)
        sim = SoilSim(cfg, num_envs=3, backend="taichi", arch="cpu", storage=storage)
        sim.deposit_piles([[2.0, 1.5], [3.2, 2.2], [2.5, 0.8], [1.2, 1.6]], np.eye(2) * 0.04,
                          [0.03, 0.03, 0.02, 0.03])
        sim.settle(max_sweeps=3000)
        out = []
        for start, end in legs:
            r = sim.drive(start, end)
            out += [r.duration, r.moved_volume, r.spilled_volume]
        results.append((sim.heights(), sim._impl.particle_state(), out))
    (h_new, p_new, r_new), (h_ref, p_ref, r_ref) = results
    assert np.array_equal(h_new, h_ref)
    assert all(np.array_equal(p_new[k], p_ref[k]) for k in p_ref)
    assert all(np.array_equal(a, b) for a, b in zip(r_new, r_ref))
    assert sum(np.sum(x) for x in r_ref[2::3]) > 0, "the legs must spill, so that parcels land between sweeps"


@pytest.mark.parametrize("storage", ["ndarray", "fields"])
def test_window_moves_open_and_close_pairs_at_steep_cells(storage, monkeypatch):
    """The pairs that a moving window opens or closes are changes at its steep cells (``slippage.border_pass``),
    far from the blade: spikes that enter the window's upper side must slip when they enter, and a ridge that is
    stable while both its lower neighbours are in the window (each offer rounds to 0 quanta: excess 4 over
    two receivers) must shed one quantum when one of them leaves at the lower side. Both as sweeping the whole
    window does; each half of ``border_pass`` left out fails this test."""
    from agpnet_taichi.sim.backends import taichi_backend
    from agpnet_taichi.sim.substeps import plan_leg

    cfg = SimConfig.small_dozer(shape=(160, 200))
    thr = cfg.repose_thresholds()[0]
    start, end = np.array([[1.5, 2.0, 0.3]] * 2), np.array([[6.5, 3.55, 0.3]] * 2)
    windows = plan_leg(cfg, start, end, True).windows[:, 0]
    top = windows[0, 1]
    assert windows[-1, 1] > top + 3 and windows[-1, 0] > 12, "the window must move up past the spikes and the ridge"
    q = np.zeros((2, *cfg.shape), np.int64)
    q[:, top:top + 3:2, windows[0, 2]::3] = 5000
    q[:, 11, :] = thr + 4
    results = []
    for opens_on_changes in (True, False):
        monkeypatch.setattr(taichi_backend, "SUBSTEP_OPENS_ON_CHANGES", opens_on_changes)
        sim = SoilSim(cfg, num_envs=2, backend="taichi", arch="cpu", storage=storage)
        sim._impl.set_quanta(q, np.arange(2))
        sim.drive(start, end)
        results.append(sim._impl.get_quanta())
    assert np.array_equal(*results)
    assert not np.array_equal(results[1][:, 11], q[:, 11]), "the ridge must shed once a receiver left"
