"""The paper's sand piles: bivariate Gaussians (centre, covariance, volume), quantized to exact integer stamps.

A pile of volume V holds N = round(V / (quantum * dx^2)) quanta. Each cell within 3.5 sigma gets an integer
weight (the Gaussian density at its centre, 12 bits of resolution); with W the total weight and C_k the
cumulative weight in row-major order, cell k receives floor(N C_k / W) - floor(N C_{k-1} / W) quanta, which
telescopes to exactly N. Cells outside the site get no weight, so the whole volume lands on the site.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import SimConfig

WEIGHT_SCALE = 4096
"""A stamp's Gaussian weights are integers, the density rounded to 1 / WEIGHT_SCALE of the peak (12 bits): the
quanta are then split among the cells in exact integer arithmetic."""
REACH_SIGMAS = 3.5
"""How far (in sigmas) a pile's stamp reaches; leftover bumps keep this far from the dozer's footprint."""


@dataclass(frozen=True)
class Stamp:
    """An integer patch of quanta to add at rows [row, row + shape[0]) and columns [col, col + shape[1])."""

    row: int
    col: int
    quanta: np.ndarray


def validate_piles(config: SimConfig, centers, covariances, volumes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check pile arrays and return them as float64 arrays of shapes (N, 2), (N, 2, 2), (N,)."""
    c = np.asarray(centers, dtype=np.float64)
    if c.ndim == 1:
        c = c[None]
    n = c.shape[0]
    cov = np.asarray(covariances, dtype=np.float64)
    if cov.ndim == 2 and cov.shape == (2, 2):
        cov = np.broadcast_to(cov, (n, 2, 2))
    v = np.broadcast_to(np.asarray(volumes, dtype=np.float64), (n,)) if np.ndim(volumes) <= 1 else None
    if c.shape != (n, 2) or not np.all(np.isfinite(c)):
        raise ValueError(f"centers must be finite, of shape (N, 2), got shape {c.shape}")
    width, height = config.extent
    if np.any(c[:, 0] < 0) or np.any(c[:, 0] > width) or np.any(c[:, 1] < 0) or np.any(c[:, 1] > height):
        raise ValueError(f"centers must lie in the site, x in [0, {width}] and y in [0, {height}] m")
    if cov.shape != (n, 2, 2) or not np.all(np.isfinite(cov)):
        raise ValueError(f"covariances must be finite, of shape (N, 2, 2) or (2, 2), got shape {cov.shape}")
    if not np.allclose(cov, np.swapaxes(cov, 1, 2)) or np.any(np.linalg.eigvalsh(cov) <= 0):
        raise ValueError("covariances must be symmetric positive definite (m^2)")
    if v is None or v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"volumes must be finite and > 0 (m^3), one per pile, got {volumes!r}")
    return c, cov, np.array(v)


def gaussian_stamp(config: SimConfig, center: np.ndarray, covariance: np.ndarray, volume: float) -> Stamp:
    """The exact integer stamp of one Gaussian pile (see the module's docstring)."""
    dx = config.cell_size
    nrow, ncol = config.shape
    reach = REACH_SIGMAS * np.sqrt(np.diag(covariance))
    j0 = max(0, int(np.floor((center[0] - reach[0]) / dx)))
    j1 = min(ncol, int(np.ceil((center[0] + reach[0]) / dx)) + 1)
    i0 = max(0, int(np.floor((center[1] - reach[1]) / dx)))
    i1 = min(nrow, int(np.ceil((center[1] + reach[1]) / dx)) + 1)
    ys, xs = np.meshgrid((np.arange(i0, i1) + 0.5) * dx - center[1], (np.arange(j0, j1) + 0.5) * dx - center[0],
                         indexing="ij")
    d = np.stack([xs, ys], axis=-1)
    mahal = np.einsum("...i,ij,...j->...", d, np.linalg.inv(covariance), d)
    weights = np.rint(WEIGHT_SCALE * np.exp(-0.5 * mahal)).astype(np.int64)
    if weights.sum() == 0:  # a pile narrower than a cell: everything into the cell holding its centre
        weights[np.unravel_index(np.argmin(mahal), mahal.shape)] = 1
    total_q = int(round(volume / config.quantum_volume))
    cum = np.cumsum(weights.ravel())
    w = int(cum[-1])
    whole, rest = divmod(total_q, w)  # N c / W = whole c + rest c / W, and rest c < W^2
    if w >= 1 << 31:  # W^2 would overflow int64: exact Python integers
        cum = cum.astype(object)
    floors = whole * cum + (rest * cum) // w
    quanta = np.diff(np.concatenate([[0], floors]).astype(np.int64)).reshape(weights.shape)
    return Stamp(i0, j0, quanta.astype(np.int32))


def pile_stamps(config: SimConfig, centers, covariances, volumes) -> list[Stamp]:
    c, cov, v = validate_piles(config, centers, covariances, volumes)
    return [gaussian_stamp(config, c[k], cov[k], v[k]) for k in range(len(v))]
