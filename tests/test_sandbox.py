"""Real sand: two Kinect v2 frames of a sandbox (shared/data/real_sandbox, see its README.md) through the
perception pipeline and into the soil model.

Real sand at rest is at or below its angle of repose, so a height map measured from it must already be nearly
stable in ``SoilSim``: settling it may move only a few percent of its relief volume (the box walls and corner
posts that the ROI catches, and sensor noise, are what does move), and must conserve the soil exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
DATA = SHARED / "data" / "real_sandbox"
FRAMES = [DATA / f"kinect_v2_depth_{name}.npy" for name in ("pile", "flat")]
if not all(f.is_file() for f in FRAMES):
    pytest.skip(f"the shared folder next to the repository ({SHARED.resolve()}) with the real Kinect frames "
                "data/real_sandbox/*.npy is absent", allow_module_level=True)

from agpnet_taichi import MachineSpec, SimConfig, SoilSim
from agpnet_taichi.hardware.perception import sandbox_height_map

CELL = 0.01
FLAT_ROI = (110, 375, 110, 445)
"""The inside of the box in the flat frame. That frame was recorded with the box elsewhere in the image: the
default ROI (80, 390, 80, 470) catches its frame bar along the top (~10-14 cm above the sand) and the floor and
outer wall beyond column ~452, which give a 99th-1st percentile spread of ~19 cm instead of the sand's ~5 cm."""


def _load(name: str) -> np.ndarray:
    depth = np.load(DATA / f"kinect_v2_depth_{name}.npy")
    assert depth.dtype == np.uint16 and depth.shape == (424, 512)
    return depth


def _relief(h: np.ndarray) -> float:
    lo, hi = np.percentile(h, [1, 99])
    return float(hi - lo)


def _settle(h: np.ndarray) -> tuple[float, float, int]:
    """Settle ``h`` at a 34 deg repose angle (dry sand); the moved volume and relief volume (m^3), and the
    sweeps that moved soil."""
    sim = SoilSim(SimConfig(shape=h.shape, cell_size=CELL, repose_angle_deg=34.0, machine=MachineSpec.prototype()),
                  arch="cpu")
    sim.set_heights(h)
    before, quanta = sim.heights()[0], sim.total_quanta().copy()
    sweeps = sim.settle(max_sweeps=2000)
    after = sim.heights()[0]
    assert np.array_equal(sim.total_quanta(), quanta), "settling must conserve the soil exactly"
    moved = 0.5 * np.abs(after - before).sum() * CELL**2
    relief_volume = (before - before.min()).sum() * CELL**2
    return moved, relief_volume, sweeps


@pytest.fixture(scope="module")
def pile():
    return sandbox_height_map(_load("pile"), cell_size=CELL)


def test_pile_height_map(pile):
    # ~1.2 m x 1.0 m box at 1 cm cells, heights from the lowest sand (1st percentile) up
    assert 90 <= pile.shape[0] <= 110 and 115 <= pile.shape[1] <= 135
    assert pile.dtype == np.float64 and np.all(np.isfinite(pile))
    assert np.percentile(pile, 1) == pytest.approx(0.0, abs=1e-12)
    relief = _relief(pile)
    print(f"pile: {pile.shape} cells, relief (99th - 1st percentile) {relief * 100:.1f} cm")
    assert 0.07 <= relief <= 0.16  # README: about 11 cm


def test_pile_is_nearly_stable_at_repose(pile):
    moved, relief_volume, sweeps = _settle(pile)
    print(f"pile: settled in {sweeps} sweeps, moved {moved * 1e6:.0f} cm^3 of {relief_volume * 1e6:.0f} cm^3 "
          f"relief volume ({100 * moved / relief_volume:.2f} %)")
    assert moved < 0.05 * relief_volume


def test_flat_frame(pile):
    flat = sandbox_height_map(_load("flat"), roi=FLAT_ROI, cell_size=CELL)
    relief = _relief(flat)
    moved, relief_volume, sweeps = _settle(flat)
    print(f"flat: {flat.shape} cells, relief {relief * 100:.1f} cm, settled in {sweeps} sweeps, moved "
          f"{moved * 1e6:.0f} cm^3 of {relief_volume * 1e6:.0f} cm^3 ({100 * moved / relief_volume:.2f} %)")
    # README: about 6 cm, which is the raw depth range inside the box; the camera's ~2.6 deg tilt over the
    # 1.1 m box accounts for part of that, and the height above the fitted plane spans ~5 cm
    assert 0.03 <= relief <= 0.09
    assert relief < 0.6 * _relief(pile)  # levelled, unlike the pile
    assert moved < 0.05 * relief_volume
