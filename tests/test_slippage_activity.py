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
        results.append(sim.heights())
    assert np.array_equal(*results)
