"""The agent's observation: an ego-centric, rotated, down-sampled view of dH = H - H_des around the dozer.

This module is the single definition of the view's geometry (numpy only, no Taichi). The Taichi kernel
(``kernels/observation.py``) and the light backend sample the site through ``sampling_frame`` below, and a
planner turns action pixels into world points with ``pixel_centres``: all of them use the same numbers.

Geometry
--------
A pose is (x, y, yaw): the machine's reference point in metres and its heading in radians, measured from +x
towards +y. Heading f = (cos yaw, sin yaw); the dozer's right is r = (sin yaw, -cos yaw) (f turned by -90 deg).
Site cell (i, j) (row i along y, column j along x) covers [j dx, (j+1) dx) x [i dx, (i+1) dx); its centre is
((j + 0.5) dx, (i + 0.5) dx).

The view has m rows and n columns of full-resolution samples, each of edge dx (the site's cell size), and
faces "up": row 0 is the farthest ahead. *View coordinates* (row, col) are continuous: the view spans
[0, m) x [0, n), sample (a, b) covers [a, a+1) x [b, b+1) and is centred at (a + 0.5, b + 0.5). The dozer's
reference point sits at view coordinates (r0, c0) = (dozer_row * m, n / 2). A point at view coordinates
(row, col) is the world point

    xy = (x, y) + (r0 - row) dx f + (col - c0) dx r

so one row up is dx forward along the heading and one column right is dx to the dozer's right. Each sample
reads the site cell that contains its centre, which is the nearest cell centre, ``(floor(y / dx),
floor(x / dx))``; a centre outside [0, W dx) x [0, H dx) is *outside*.

Down-sampled pixel (R, C), 0 <= R < m >> N and 0 <= C < n >> N, is the block of samples a in [R 2^N, (R+1) 2^N),
b in [C 2^N, (C+1) 2^N); its centre is at view coordinates ((R + 0.5) 2^N, (C + 0.5) 2^N), and its flat index
is p = R (n >> N) + C (row-major, as a ``MultiDiscrete`` action). With the defaults (128 x 128 view, N = 3,
dozer_row 0.75) the reference point lies on the corner shared by pixels (11, 7), (11, 8), (12, 7) and (12, 8);
``world_to_pixel`` puts it in (12, 8), the pixel whose top-left corner it is.

Channels (float32, shape ``config.shape`` per env):

- 0: the mean over the pixel's 2^N x 2^N samples of clip(dH / dh_range, -1, 1), dH = H - H_des; an outside
  sample counts 0. The clip is done on integer quanta at +-round(dh_range / quantum) quanta (exact when
  dh_range is a whole number of quanta, as the default 0.5 m of 1e-5 m quanta is), so the sums are exact.
- 1: the fraction of the pixel's samples that are outside the site (0 inside, 1 wholly outside).

To make the Taichi kernel and the numpy reference agree bit for bit whatever the rounding of floor() at cell
borders, the sample centres are not computed in floating point on each side: ``sampling_frame`` gives, per
env, the centre of sample (0, 0) and the steps of one row down and one column right in site-cell units as
int64 fixed point with ``FRAC_BITS`` fractional bits (rounded once, in float64, from the formula above; an
error of at most 2^-33 cell per term). Sample (a, b) is at O + a D + b E, and its cell is that value shifted
right by ``FRAC_BITS`` (floor). The integer sums of the clipped quanta and outside counts are then the same in
both implementations; only the final division to float32 is done by each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..checks import is_int

FRAC_BITS = 32
"""Fractional bits of the fixed-point sample positions (in site cells)."""
MAX_VIEW = 8192
"""Largest view side (samples); with sites up to 8192 cells the fixed-point positions stay below 2^48."""
MAX_DOWNSAMPLE_LOG2 = 6


@dataclass(frozen=True)
class ObservationConfig:
    """The ego-centric view: its size in site cells, the down-sampling, dH's range and where the dozer sits."""

    view: tuple[int, int] = (128, 128)
    """(m rows, n columns) of the view in site cells; both divisible by 2^downsample_log2."""
    downsample_log2: int = 3
    """N: the view is down-sampled by 2^N in each direction (the paper's best is 3), N in [0, 6]."""
    dh_range: float = 0.5
    """dH (m) that maps to +-1 in channel 0: channel 0 is clip(dH / dh_range, -1, 1), averaged per pixel."""
    dozer_row: float = 0.75
    """Where the dozer's reference point sits, as a fraction of the view's rows from the top, in [0, 1]
    (it is always on the centre column). 0.75: three quarters of the view lie ahead of the dozer."""

    def __post_init__(self) -> None:
        n = self.downsample_log2
        if not (isinstance(n, (int, np.integer)) and not isinstance(n, bool) and 0 <= n <= MAX_DOWNSAMPLE_LOG2):
            raise ValueError(f"downsample_log2 must be an integer in [0, {MAX_DOWNSAMPLE_LOG2}], got {n!r}")
        object.__setattr__(self, "downsample_log2", int(n))
        try:
            view = tuple(self.view)
        except TypeError:
            view = ()
        s = 1 << int(n)
        if not (len(view) == 2 and all(is_int(v) and s <= v <= MAX_VIEW and v % s == 0 for v in view)):
            raise ValueError(f"view must be two integers (rows, cols) in [{s}, {MAX_VIEW}], each divisible by "
                             f"2^downsample_log2 = {s}, got {self.view!r}")
        object.__setattr__(self, "view", (int(view[0]), int(view[1])))
        d = self.dh_range
        if not (isinstance(d, (int, float, np.floating)) and not isinstance(d, bool) and math.isfinite(d) and d > 0):
            raise ValueError(f"dh_range must be a finite number > 0 (m), got {d!r}")
        r = self.dozer_row
        if not (isinstance(r, (int, float, np.floating)) and not isinstance(r, bool) and math.isfinite(r)
                and 0 <= r <= 1):
            raise ValueError(f"dozer_row must be a number in [0, 1], got {r!r}")

    @property
    def block(self) -> int:
        """2^N: the side, in samples, of one down-sampled pixel."""
        return 1 << self.downsample_log2

    @property
    def pixel_grid(self) -> tuple[int, int]:
        """(m >> N, n >> N): rows and columns of the down-sampled view."""
        return self.view[0] >> self.downsample_log2, self.view[1] >> self.downsample_log2

    @property
    def shape(self) -> tuple[int, int, int]:
        """(channels, rows, cols) of one env's observation."""
        return (2, *self.pixel_grid)

    @property
    def pixels(self) -> int:
        """P = (m >> N) (n >> N): the number of down-sampled pixels, the size of each sub-action's space."""
        rows, cols = self.pixel_grid
        return rows * cols

    @property
    def dozer_view(self) -> tuple[float, float]:
        """(r0, c0): the dozer's reference point in view coordinates."""
        return self.dozer_row * self.view[0], self.view[1] / 2

    def clip_quanta(self, quantum: float) -> int:
        """The clip range of dH in whole quanta: round(dh_range / quantum), in [1, 2^40]."""
        q = round(self.dh_range / quantum)
        if not 1 <= q <= 1 << 40:
            raise ValueError(f"dh_range must be between one and 2^40 height quanta ({quantum:g} m), got "
                             f"{self.dh_range!r}")
        return int(q)


# ---- geometry --------------------------------------------------------------------------------------------
def _poses(poses) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"poses must have shape (B, 3), got {p.shape}")
    return p


def _axes(p: np.ndarray, ndim: int) -> tuple[np.ndarray, ...]:
    """x, y, f and r of poses (B, 3), each shaped (B, 1, ..., 1) to broadcast against arrays of ``ndim``."""
    shape = (p.shape[0],) + (1,) * max(ndim - 1, 0)
    x, y, yaw = (p[:, k].reshape(shape) for k in range(3))
    c, s = np.cos(yaw), np.sin(yaw)
    return x, y, c, s, s, -c


def _per_env(a, b_envs: int, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 0:
        a = np.broadcast_to(a, (b_envs,))
    if a.shape[0] not in (1, b_envs):
        raise ValueError(f"{name} must have shape (B,) or (B, ...) with B = {b_envs}, got {a.shape}")
    return a


def view_to_world(poses, rows, cols, config: ObservationConfig, cell_size: float) -> np.ndarray:
    """World points (m), shape (..., 2), of view coordinates (rows, cols): continuous, the view spanning
    [0, m) x [0, n) and sample (a, b) centred at (a + 0.5, b + 0.5). ``rows`` and ``cols`` broadcast together
    to (B,) or (B, ...) (axis 0 the env; a scalar is the same point in every env)."""
    p = _poses(poses)
    r, c = np.broadcast_arrays(np.asarray(rows, np.float64), np.asarray(cols, np.float64))
    r, c = _per_env(r, len(p), "rows"), _per_env(c, len(p), "cols")
    x, y, fx, fy, rx, ry = _axes(p, r.ndim)
    r0, c0 = config.dozer_view
    ahead, right = (r0 - r) * cell_size, (c - c0) * cell_size
    return np.stack([x + ahead * fx + right * rx, y + ahead * fy + right * ry], axis=-1)


def world_to_view(poses, xy, config: ObservationConfig, cell_size: float) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of ``view_to_world``: continuous view coordinates (rows, cols) of world points xy (m),
    shape (B, 2) or (B, ..., 2)."""
    p = _poses(poses)
    q = np.asarray(xy, np.float64)
    if q.ndim < 2 or q.shape[-1] != 2 or q.shape[0] not in (1, len(p)):
        raise ValueError(f"xy must have shape (B, 2) or (B, ..., 2) with B = {len(p)}, got {q.shape}")
    x, y, fx, fy, rx, ry = _axes(p, q.ndim - 1)
    dx_, dy_ = q[..., 0] - x, q[..., 1] - y
    r0, c0 = config.dozer_view
    return r0 - (dx_ * fx + dy_ * fy) / cell_size, c0 + (dx_ * rx + dy_ * ry) / cell_size


def pixel_view(pixel_index, config: ObservationConfig) -> tuple[np.ndarray, np.ndarray]:
    """View coordinates (rows, cols) of the centres of down-sampled pixels p in [0, pixels)."""
    p = np.asarray(pixel_index)
    if not np.issubdtype(p.dtype, np.integer):
        if not np.all(np.isfinite(p)) or not np.array_equal(p, np.round(p)):
            raise ValueError(f"pixel_index must be integers in [0, {config.pixels}), got {pixel_index!r}")
        p = p.astype(np.int64)
    if np.any(p < 0) or np.any(p >= config.pixels):
        raise ValueError(f"pixel_index must be integers in [0, {config.pixels}), got {pixel_index!r}")
    cols = config.pixel_grid[1]
    s = config.block
    return (p // cols + 0.5) * s, (p % cols + 0.5) * s


def pixel_centres(poses, pixel_index, config: ObservationConfig, cell_size: float) -> np.ndarray:
    """World points (m) of the centres of down-sampled pixels: ``pixel_index`` (B,) or (B, K) gives, per env,
    flat indices p in [0, pixels) (row p // (n >> N), column p % (n >> N)); returns (B, 2) or (B, K, 2)."""
    rows, cols = pixel_view(pixel_index, config)
    return view_to_world(poses, rows, cols, config, cell_size)


def world_to_pixel(poses, xy, config: ObservationConfig, cell_size: float) -> np.ndarray:
    """The flat index of the down-sampled pixel that contains each world point xy (m), shape (B, 2) or
    (B, K, 2): int64 (B,) or (B, K), -1 where the point lies outside the view."""
    rows, cols = world_to_view(poses, xy, config, cell_size)
    m, n = config.view
    inside = (rows >= 0) & (rows < m) & (cols >= 0) & (cols < n)
    a = np.floor(np.where(inside, rows, 0)).astype(np.int64) >> config.downsample_log2
    b = np.floor(np.where(inside, cols, 0)).astype(np.int64) >> config.downsample_log2
    return np.where(inside, a * config.pixel_grid[1] + b, -1)


def sampling_frame(poses, config: ObservationConfig, cell_size: float) -> np.ndarray:
    """Per env, int64 (B, 6): (Ox, Oy, Dx, Dy, Ex, Ey) in site cells, fixed point with ``FRAC_BITS``
    fractional bits: O the centre of sample (0, 0), D the step of one row down (-f), E of one column right
    (r). Sample (a, b) is at O + a D + b E (x in columns, y in rows of the site)."""
    p = _poses(poses)
    if not np.all(np.isfinite(p)):
        raise ValueError("poses must be finite")
    if np.any(np.abs(p[:, :2]) / cell_size > 2 * MAX_VIEW):
        raise ValueError(f"poses must lie within {2 * MAX_VIEW} cells of the origin")
    x, y, fx, fy, rx, ry = _axes(p, 1)
    r0, c0 = config.dozer_view
    ahead, right = r0 - 0.5, 0.5 - c0
    frame = np.stack([x / cell_size + ahead * fx + right * rx, y / cell_size + ahead * fy + right * ry,
                      -fx, -fy, rx, ry], axis=-1)
    return np.rint(frame * float(1 << FRAC_BITS)).astype(np.int64)


# ---- the reference implementation ------------------------------------------------------------------------
def observe_numpy(heights_q: np.ndarray, target_q: np.ndarray, poses, config: ObservationConfig,
                  cell_size: float, quantum: float) -> np.ndarray:
    """The observation (B, 2, m >> N, n >> N) float32 of integer heights and targets (B, H, W) in quanta, in
    numpy: the light backend's implementation and the Taichi kernel's reference. Views whose axes run along the
    site's (the dozer faces the piles after every action) take the integral-image path, the others the
    per-sample one; both give the same integers, so the same floats."""
    h = np.asarray(heights_q)
    frame = sampling_frame(poses, config, cell_size)
    lq = config.clip_quanta(quantum)
    clipped = np.clip(h.astype(np.int64) - np.asarray(target_q), -lq, lq)
    one = np.int64(1) << FRAC_BITS
    aligned = np.all(np.isin(frame[:, 2:], (-one, 0, one)), axis=1) & \
        (np.count_nonzero(frame[:, 2:], axis=1) == 2)
    total = np.empty((h.shape[0], *config.pixel_grid), np.int64)
    outside = np.empty_like(total)
    for sel, block_sums in ((aligned, _aligned_block_sums), (~aligned, _sampled_block_sums)):
        if sel.any():
            total[sel], outside[sel] = block_sums(clipped[sel], frame[sel], config)
    s = config.block
    out = np.empty((h.shape[0], *config.shape), np.float32)
    out[:, 0] = total.astype(np.float32) / np.float32(lq * s * s)
    out[:, 1] = outside.astype(np.float32) / np.float32(s * s)
    return out


def _sampled_block_sums(clipped: np.ndarray, frame: np.ndarray, config: ObservationConfig):
    """Per pixel, the sum of the clipped dH at its samples and the count of its samples outside the site: every
    sample's cell gathered by flat index, with one extra cell of 0 for those outside."""
    nb, nrow, ncol = clipped.shape
    (m, n), s, (mh, nw) = config.view, config.block, config.pixel_grid
    a = np.arange(m, dtype=np.int64)[None, :, None]
    b = np.arange(n, dtype=np.int64)[None, None, :]
    f = [frame[:, k, None, None] for k in range(6)]
    j = (f[0] + a * f[2] + b * f[4]) >> FRAC_BITS
    i = (f[1] + a * f[3] + b * f[5]) >> FRAC_BITS
    inside = (i >= 0) & (i < nrow) & (j >= 0) & (j < ncol)
    flat = np.append(clipped.ravel(), 0)
    i *= ncol
    i += j
    i += (np.arange(nb, dtype=np.int64) * (nrow * ncol))[:, None, None]
    samples = flat[np.where(inside, i, flat.size - 1)]
    return (samples.reshape(nb, mh, s, nw, s).sum(axis=(2, 4)),
            (~inside).reshape(nb, mh, s, nw, s).sum(axis=(2, 4)))


def _aligned_block_sums(clipped: np.ndarray, frame: np.ndarray, config: ObservationConfig):
    """The same for views whose row and column steps are unit steps along the site's axes: a pixel's samples are
    then a rectangle of s x s cells, summed over its part inside the site from an integral image."""
    nb, nrow, ncol = clipped.shape
    s, (mh, nw) = config.block, config.pixel_grid
    integral = np.zeros((nb, nrow + 1, ncol + 1), np.int64)
    np.cumsum(np.cumsum(clipped, axis=1), axis=2, out=integral[:, 1:, 1:])
    origin = frame[:, :2] >> FRAC_BITS                         # the cell of sample (0, 0), (j, i)
    down, right = frame[:, 2:4] >> FRAC_BITS, frame[:, 4:6] >> FRAC_BITS  # unit steps (dj, di)
    first_a, first_b = np.arange(mh) * s, np.arange(nw) * s
    corners = [origin[:, None, None, :] + down[:, None, None, :] * (first_a[:, None, None] + da)
               + right[:, None, None, :] * (first_b[None, :, None] + db) for da in (0, s - 1) for db in (0, s - 1)]
    lo, hi = np.minimum.reduce(corners), np.maximum.reduce(corners)    # (nb, mh, nw, 2): (j, i)
    j0, i0 = np.clip(lo[..., 0], 0, ncol), np.clip(lo[..., 1], 0, nrow)
    j1, i1 = np.clip(hi[..., 0] + 1, 0, ncol), np.clip(hi[..., 1] + 1, 0, nrow)
    j1, i1 = np.maximum(j1, j0), np.maximum(i1, i0)
    env = np.arange(nb)[:, None, None]
    total = integral[env, i1, j1] - integral[env, i0, j1] - integral[env, i1, j0] + integral[env, i0, j0]
    return total, s * s - (i1 - i0) * (j1 - j0)
