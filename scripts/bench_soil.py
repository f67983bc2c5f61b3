#!/usr/bin/env python
"""Benchmark of the soil simulator on the CPU: slippage kernels and batched blade legs.

This is a benchmark, not a test. It measures

1. slippage cell-updates per second (cells x sweeps / s) of the Taichi kernels ``kernels.slippage.slip_rates``
   + ``slip_apply`` and of ``slip_pair``, called the way ``TaichiBackend._sweeps`` calls them (ti.ndarray
   buffers, full-site window, blade mask all zero, a rough random height field so that every cell moves),
   against a vectorized numpy version and a numba ``@njit(parallel=True)`` version of the same rule on int32
   quanta. Before timing, numpy and numba must give bit-identical heights and per-sweep transfer counts;

2. blade sub-steps per second of one batched blade-down leg through ``SoilSim.drive`` (flat 0.1 m layer plus
   three Gaussian piles), for the taichi and the light backend: sub-steps = ceil(leg length / cell size), and
   sub-steps/s = sub-steps x B / seconds.

``--probe`` adds the "where the time goes" runs: the shipped ti.funcs ``rates_pass`` / ``apply_pass`` on
ndarrays (the shipped kernels) and on ``ti.field``s (through the template kernels below), the launch cost of
empty kernels, and a bit-identity check against numpy with random blade/load masks and per-env windows.
``--threads`` reruns the slippage in child processes, one per CPU thread count (Taichi initializes once per
process).

Usage::

    python scripts/bench_soil.py                  # the full run (B in 1, 16, 64; 128^2, 300^2, 600^2)
    python scripts/bench_soil.py --quick          # B in 1, 16 at 128^2 and 300^2, few repetitions
    python scripts/bench_soil.py --no-leg --probe --sizes 128,300 --envs 1,16,64
    python scripts/bench_soil.py --quick --threads 1,2 --no-leg

numba is a benchmark-only dependency (``pip install -e .[bench]``).
"""

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time

import numpy as np
import taichi as ti
from agpnet_taichi.kernels import slippage as slip_k
from agpnet_taichi.kernels.slippage import ALL_AWAKE, BAND_ROWS, FAR, ONE, SHARE_BITS, SLACK_BITS
from agpnet_taichi.kernels.types import BLADE, LOAD, Spans, Stamps

try:
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - the message is the point
    numba = None

MEMORY_LIMIT = 4 * 2**30
"""Skip a combination whose estimated memory exceeds this (bytes)."""
SLIP_BYTES_PER_CELL = 80
"""Taichi buffers (h, scratch, rate, share, wall: 17 B, twice), the initial field, numpy temporaries, numba
buffers."""
LEG_BYTES_PER_CELL = 40
"""Taichi backend buffers (21 B) and the light backend's int64 heights, target and copies."""
TARGETS = {"numba": 0.8, "numpy": 5.0, "leg_b64": 10.0}
CHECK_SWEEPS = 4
"""Sweeps after which numpy and numba must equal the Taichi kernels bit for bit (even: slip_pair does two)."""
PROBE_REPS = 8
PROBE_MAX_CELLS = 6e6
Heights, Mask, Rates = (ti.types.ndarray(dtype=t, ndim=3) for t in (ti.i32, ti.u8, ti.f32))
Windows, Counts = ti.types.ndarray(dtype=ti.i32, ndim=2), ti.types.ndarray(dtype=ti.i64, ndim=2)
"""The ndarray arguments of the shipped slippage kernels (for the empty kernels of the launch cost)."""


# ---------------------------------------------------------------------------------------------------------
# The rule in numpy (the reference)
# ---------------------------------------------------------------------------------------------------------
NEIGHBOURS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]


def _slices(di: int, dj: int, nrow: int, ncol: int):
    """Slices of the cells a whose neighbour a + (di, dj) lies in the site, and of those neighbours."""
    ra = slice(max(0, -di), nrow - max(0, di))
    ca = slice(max(0, -dj), ncol - max(0, dj))
    rn = slice(ra.start + di, ra.stop + di)
    cn = slice(ca.start + dj, ca.stop + dj)
    return (slice(None), ra, ca), (slice(None), rn, cn)


def _closed_pairs(wall: np.ndarray | None) -> dict:
    """Per direction, the pairs that the mask closes: either cell is the blade, or only one is in the load."""
    if wall is None:
        return {}
    closed = {}
    for di, dj in NEIGHBOURS:
        a, n = _slices(di, dj, *wall.shape[1:])
        closed[di, dj] = (wall[a] != wall[n]) | (wall[a] == BLADE)
    return closed


def _numpy_scale(offered: np.ndarray, drop: np.ndarray) -> np.ndarray:
    """``kernels.slippage._scale``: the share of ``offered`` quanta that moves at most drop // 2, in ONE-ths."""
    cap = (drop // 2).astype(np.int64)
    return np.where(offered <= cap, ONE, (cap << SHARE_BITS) // np.maximum(offered, 1)).astype(np.int32)


def numpy_sweep(h: np.ndarray, ta: int, td: int, wall: np.ndarray | None = None):
    """One Jacobi sweep of ``kernels.slippage`` over the whole site: returns the new heights and the quanta
    moved per env. Neighbours outside the site contribute no flow, nor do pairs closed by the mask ``wall``."""
    nrow, ncol = h.shape[1:]
    closed = _closed_pairs(wall)
    largest, total, offered_in = (np.zeros(h.shape, np.int32) for _ in range(3))
    drop_out, drop_in = np.full(h.shape, FAR, np.int32), np.full(h.shape, FAR, np.int32)
    excess = {}
    for di, dj in NEIGHBOURS:
        a, n = _slices(di, dj, nrow, ncol)
        d = h[a] - h[n]
        e = np.maximum(d - (td if di and dj else ta), 0)
        if closed:
            e[closed[di, dj]] = 0
        excess[di, dj] = e  # of the cells a over their neighbours n, and so of n's donors
        np.maximum(largest[a], e, out=largest[a])
        total[a] += e
        np.minimum(drop_out[a], np.where(e > 0, d, FAR), out=drop_out[a])
        offered_in[n] += e // 2
        np.minimum(drop_in[n], np.where(e > 0, d, FAR), out=drop_in[n])
    m = np.minimum(largest, drop_out)
    m -= (m >> SLACK_BITS) + 1
    rate = np.float32(0.5) * m.astype(np.float32)
    np.divide(rate, total.astype(np.float32), out=rate, where=total > 0)
    rate[total <= 0] = 0
    share = _numpy_scale(offered_in, drop_in)
    delta = np.zeros(h.shape, np.int32)
    moved = np.zeros(h.shape[0], np.int64)
    for di, dj in NEIGHBOURS:
        a, n = _slices(di, dj, nrow, ncol)
        q = np.floor(excess[di, dj].astype(np.float32) * rate[a]).astype(np.int64)
        t = ((q * share[n]) >> SHARE_BITS).astype(np.int32)
        delta[a] -= t
        delta[n] += t
        moved += t.sum(axis=(1, 2), dtype=np.int64)
    return h + delta, moved


def numpy_window_sweep(h: np.ndarray, wall: np.ndarray, win: np.ndarray, ta: int, td: int):
    """One sweep with a mask and per-env windows [i0, i1) x [j0, j1): each window is swept as a site of its
    own, and the cells outside it keep their heights."""
    new, moved = h.copy(), np.zeros(h.shape[0], np.int64)
    for b, (i0, i1, j0, j1) in enumerate(win):
        box = (slice(b, b + 1), slice(i0, i1), slice(j0, j1))
        new[box], m = numpy_sweep(h[box], ta, td, wall[box])
        moved[b] = m[0]
    return new, moved


# ---------------------------------------------------------------------------------------------------------
# The rule in numba: the window clamping only at the border, so that the interior vectorizes
# ---------------------------------------------------------------------------------------------------------
if numba is not None:

    @njit(inline="always")
    def _scale(offered, drop):
        cap = np.int64(drop // 2)
        return np.int32(ONE) if offered <= cap else np.int32((cap << SHARE_BITS) // offered)

    @njit(inline="always")
    def _rate_cell(src, b, i, j, nrow, ncol, ta, td, border):
        """(rate, share) of cell (i, j). ``border``: check that each neighbour lies in the site (a literal, so
        that the interior's calls drop the checks)."""
        c = src[b, i, j]
        largest, total, drop_out, offered_in, drop_in = 0, 0, FAR, 0, FAR
        for di in range(-1, 2):
            for dj in range(-1, 2):
                ni, nj = i + di, j + dj
                if (di != 0 or dj != 0) and (not border or (0 <= ni < nrow and 0 <= nj < ncol)):
                    thr = td if (di != 0 and dj != 0) else ta
                    d = c - src[b, ni, nj]
                    e_out, e_in = max(d - thr, 0), max(-d - thr, 0)
                    largest = max(largest, e_out)
                    total += e_out
                    if e_out > 0:
                        drop_out = min(drop_out, d)
                    offered_in += e_in // 2
                    if e_in > 0:
                        drop_in = min(drop_in, -d)
        m = min(largest, drop_out)
        m -= (m >> SLACK_BITS) + 1
        r = np.float32(0.5) * np.float32(m) / np.float32(total) if total > 0 else np.float32(0.0)
        return r, _scale(offered_in, drop_in)

    @njit(inline="always")
    def _apply_cell(src, rate, share, b, i, j, nrow, ncol, ta, td, border):
        """(new height, outflow) of cell (i, j)."""
        c = src[b, i, j]
        delta, out = 0, 0
        for di in range(-1, 2):
            for dj in range(-1, 2):
                ni, nj = i + di, j + dj
                if (di != 0 or dj != 0) and (not border or (0 <= ni < nrow and 0 <= nj < ncol)):
                    d = c - src[b, ni, nj]
                    e = max(abs(d) - (td if (di != 0 and dj != 0) else ta), 0)
                    if d > 0:
                        o = (np.int64(math.floor(np.float32(e) * rate[b, i, j])) * share[b, ni, nj]) >> SHARE_BITS
                        delta -= o
                        out += o
                    else:
                        q = np.int64(math.floor(np.float32(e) * rate[b, ni, nj]))
                        delta += (q * share[b, i, j]) >> SHARE_BITS
        return c + delta, out

    @njit(parallel=True)
    def numba_rates(src, ta, td, rate, share):
        nb, nrow, ncol = src.shape
        for t in prange(nb * nrow):
            b, i = t // nrow, t % nrow
            edge = i == 0 or i == nrow - 1
            for j in range(ncol):
                if edge or j == 0 or j == ncol - 1:
                    rate[b, i, j], share[b, i, j] = _rate_cell(src, b, i, j, nrow, ncol, ta, td, True)
                else:
                    rate[b, i, j], share[b, i, j] = _rate_cell(src, b, i, j, nrow, ncol, ta, td, False)

    @njit(parallel=True)
    def numba_apply(src, rate, share, ta, td, dst, row_out):
        nb, nrow, ncol = src.shape
        for t in prange(nb * nrow):
            b, i = t // nrow, t % nrow
            edge = i == 0 or i == nrow - 1
            acc = 0
            for j in range(ncol):
                if edge or j == 0 or j == ncol - 1:
                    dst[b, i, j], o = _apply_cell(src, rate, share, b, i, j, nrow, ncol, ta, td, True)
                else:
                    dst[b, i, j], o = _apply_cell(src, rate, share, b, i, j, nrow, ncol, ta, td, False)
                acc += o
            row_out[t] = acc


class NumbaSlip:
    """Ping-pong buffers and the two numba passes (full site, empty mask)."""

    def __init__(self, h0: np.ndarray, ta: int, td: int):
        self.h0, self.ta, self.td = h0, ta, td
        self.a, self.b = h0.copy(), np.empty_like(h0)
        self.rate, self.share = np.zeros(h0.shape, np.float32), np.zeros(h0.shape, np.int32)
        self.row_out = np.zeros(h0.shape[0] * h0.shape[1], np.int64)
        self.log: list[np.ndarray] = []

    def reset(self):
        self.a[...] = self.h0
        self.log = []

    def sweeps(self, n: int):
        for _ in range(n):
            numba_rates(self.a, self.ta, self.td, self.rate, self.share)
            numba_apply(self.a, self.rate, self.share, self.ta, self.td, self.b, self.row_out)
            self.log.append(self.row_out.reshape(self.h0.shape[:2]).sum(axis=1))
            self.a, self.b = self.b, self.a

    @property
    def moved(self):
        return np.stack(self.log, axis=1)

    def heights(self):
        return self.a


class NumpySlip:
    """numpy sweeps over the full site, or with a mask and per-env windows where ``window`` is given."""

    def __init__(self, h0: np.ndarray, ta: int, td: int, wall: np.ndarray | None = None,
                 window: np.ndarray | None = None):
        self.h0, self.ta, self.td, self.wall, self.window = h0, ta, td, wall, window
        self.reset()

    def reset(self):
        self.h, self.log = self.h0.copy(), []

    def sweeps(self, n: int):
        for _ in range(n):
            if self.window is None:
                self.h, moved = numpy_sweep(self.h, self.ta, self.td)
            else:
                self.h, moved = numpy_window_sweep(self.h, self.wall, self.window, self.ta, self.td)
            self.log.append(moved)

    @property
    def moved(self):
        return np.stack(self.log, axis=1)

    def heights(self):
        return self.h


# ---------------------------------------------------------------------------------------------------------
# Taichi: the shipped kernels on ndarrays, the shipped ti.funcs on fields, and empty kernels
# ---------------------------------------------------------------------------------------------------------
@ti.kernel
def fl_rates(src: ti.template(), wall: ti.template(), win: ti.template(), wh: ti.i32, ww: ti.i32, ta: ti.i32,
             td: ti.i32, rate: ti.template(), share: ti.template(), stamp: Stamps, spans: Spans, since: ti.i32,
             sweep_id: ti.i32):
    """``slip_rates`` on fields."""
    slip_k.rates_pass(src, wall, win, wh, ww, ta, td, rate, share, stamp, spans, since, sweep_id)


@ti.kernel
def fl_apply(src: ti.template(), dst: ti.template(), wall: ti.template(), rate: ti.template(),
             share: ti.template(), win: ti.template(), wh: ti.i32, ww: ti.i32, ta: ti.i32, td: ti.i32,
             moved: ti.template(), sweep: ti.i32, stamp: Stamps, spans: Spans, since: ti.i32, sweep_id: ti.i32):
    """``slip_apply`` on fields."""
    slip_k.apply_pass(src, dst, wall, rate, share, win, wh, ww, ta, td, moved, sweep, stamp, spans, since, sweep_id)


@ti.kernel
def nd_empty_rates(src: Heights, wall: Mask, win: Windows, wh: ti.i32, ww: ti.i32, ta: ti.i32, td: ti.i32,
                   rate: Rates, share: Heights, stamp: Stamps, spans: Spans, since: ti.i32, sweep_id: ti.i32):
    """The arguments of ``slip_rates`` and no work: the launch cost."""


@ti.kernel
def nd_empty_apply(src: Heights, dst: Heights, wall: Mask, rate: Rates, share: Heights, win: Windows,
                   wh: ti.i32, ww: ti.i32, ta: ti.i32, td: ti.i32, moved: Counts, sweep: ti.i32, stamp: Stamps,
                   spans: Spans, since: ti.i32, sweep_id: ti.i32):
    pass


@ti.kernel
def fl_empty_rates(src: ti.template(), wall: ti.template(), win: ti.template(), wh: ti.i32, ww: ti.i32,
                   ta: ti.i32, td: ti.i32, rate: ti.template(), share: ti.template(), stamp: Stamps, spans: Spans,
                   since: ti.i32):
    pass


@ti.kernel
def fl_empty_apply(src: ti.template(), dst: ti.template(), wall: ti.template(), rate: ti.template(),
                   share: ti.template(), win: ti.template(), wh: ti.i32, ww: ti.i32, ta: ti.i32, td: ti.i32,
                   moved: ti.template(), sweep: ti.i32, stamp: Stamps, spans: Spans, since: ti.i32,
                   sweep_id: ti.i32):
    pass


class TaichiSlip:
    """Taichi slippage on ti.ndarray buffers (the shipped kernels, as ``TaichiBackend._sweeps`` calls them) or
    on ``ti.field``s (one dense SNode each, the shipped ti.funcs through ``fl_rates`` / ``fl_apply``).

    ``pair=True`` (ndarrays only): ``slip_pair``, two sweeps per launch, as ``_sweeps`` does; otherwise
    ``slip_rates`` then ``slip_apply`` per sweep, ping-ponging the buffers. ``empty=True``: kernels with the
    same arguments and no body. The results are read from the buffer the last sweep wrote.
    """

    def __init__(self, h0: np.ndarray, ta: int, td: int, fields: bool = False, pair: bool = False,
                 empty: bool = False):
        assert not (pair and (fields or empty)), "slip_pair is an ndarray kernel"
        self.ta, self.td, self.pair, self.tree = ta, td, pair, None
        # Sweeps visit every row (since = ALL_AWAKE; slip_pair's second sweep those that changed in its first).
        self.stamp = ti.ndarray(ti.i32, (h0.shape[0], -(-h0.shape[1] // BAND_ROWS)))
        self.spans = ti.ndarray(ti.i32, (h0.shape[0], 2, -(-h0.shape[1] // BAND_ROWS), 2))
        if fields:
            self._make_fields(h0.shape)
            self.rates, self.apply = (fl_empty_rates, fl_empty_apply) if empty else (fl_rates, fl_apply)
        else:
            self.h, self.scratch = ti.ndarray(ti.i32, h0.shape), ti.ndarray(ti.i32, h0.shape)
            self.rate, self.wall = ti.ndarray(ti.f32, h0.shape), ti.ndarray(ti.u8, h0.shape)
            self.share = ti.ndarray(ti.i32, h0.shape)
            self.counts = ti.ndarray(ti.i64, (h0.shape[0], 32))
            self.window = None
            self.rates, self.apply = (nd_empty_rates, nd_empty_apply) if empty else (slip_k.slip_rates,
                                                                                     slip_k.slip_apply)
        self.load(h0)

    def _make_fields(self, shape: tuple[int, int, int]):
        fb = ti.FieldsBuilder()
        self.h, self.scratch, self.rate = ti.field(ti.i32), ti.field(ti.i32), ti.field(ti.f32)
        self.share, self.wall = ti.field(ti.i32), ti.field(ti.u8)
        self.counts, self.window = ti.field(ti.i64), ti.field(ti.i32)
        for f in (self.h, self.scratch, self.rate, self.share, self.wall):  # one dense array each (SoA), like ndarrays
            fb.dense(ti.ijk, shape).place(f)
        fb.dense(ti.ij, (shape[0], 32)).place(self.counts)
        fb.dense(ti.ij, (shape[0], 4)).place(self.window)
        self.tree = fb.finalize()

    def load(self, h0: np.ndarray, wall: np.ndarray | None = None, window: np.ndarray | None = None):
        """A new case of the same shape: initial heights, mask (default all zero) and per-env windows (default
        the whole site). Outside the windows, h keeps h0 and scratch whatever it held."""
        nb, nrow, ncol = h0.shape
        window = np.tile(np.array([0, nrow, 0, ncol], np.int32), (nb, 1)) if window is None else window
        self.h0 = h0
        self.extent = (int((window[:, 1] - window[:, 0]).max()), int((window[:, 3] - window[:, 2]).max()))
        if wall is None:
            self.wall.fill(0)
        else:
            self.wall.from_numpy(wall)
        if self.tree is None:
            self.window = window
        else:
            self.window.from_numpy(window)
        self.reset()

    def reset(self):
        self.h.from_numpy(self.h0)
        self.counts.fill(0)
        self.a, self.b = self.h, self.scratch

    def sweeps(self, n: int):
        (wh, ww), ta, td = self.extent, self.ta, self.td
        if self.pair:
            assert n % 2 == 0
            for s in range(0, n, 2):
                slip_k.slip_pair(self.h, self.scratch, self.wall, self.rate, self.share, self.window, wh, ww, ta, td,
                                 self.counts, s % 32, self.stamp, self.spans, ALL_AWAKE, s)
        else:
            for s in range(n):
                self.rates(self.a, self.wall, self.window, wh, ww, ta, td, self.rate, self.share, self.stamp,
                           self.spans, ALL_AWAKE, s)
                self.apply(self.a, self.b, self.wall, self.rate, self.share, self.window, wh, ww, ta, td,
                           self.counts, s % 32, self.stamp, self.spans, ALL_AWAKE, s)
                self.a, self.b = self.b, self.a
        ti.sync()

    def heights(self):
        return self.a.to_numpy()

    @property
    def moved(self):
        return self.counts.to_numpy()

    def close(self):
        """Free the fields' SNode tree (ndarrays are freed with the object)."""
        if self.tree is not None:
            self.tree.destroy()
            self.tree = None


# ---------------------------------------------------------------------------------------------------------
# Checks and timing
# ---------------------------------------------------------------------------------------------------------
def rough_field(shape: tuple[int, int, int], ta: int, seed: int = 0) -> np.ndarray:
    """Uniform random heights in [0, 30 thr) quanta: most cells are over-steep towards some neighbour, and stay
    so for many sweeps."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, 30 * ta, size=shape, dtype=np.int32)


def check_identical(h0: np.ndarray, impls: dict, sweeps: int = CHECK_SWEEPS) -> tuple[str, dict]:
    """Run ``sweeps`` sweeps from h0 in every implementation and assert that the heights and the per-sweep
    transfer counts equal those of the first one bit for bit. Returns the message and the seconds each
    implementation took (its first call includes its compilation)."""
    names = list(impls)
    seconds = {}
    for name in names:
        impl = impls[name]
        impl.reset()
        t0 = time.perf_counter()
        impl.sweeps(sweeps)
        seconds[name] = time.perf_counter() - t0
    ref = impls[names[0]]
    h_ref, m_ref = ref.heights(), ref.moved[:, :sweeps]
    assert not np.array_equal(h_ref, h0), "the check field did not move"
    assert h_ref.sum(dtype=np.int64) == h0.sum(dtype=np.int64), f"{names[0]} lost mass"
    for name in names[1:]:
        diff = int(np.count_nonzero(impls[name].heights() != h_ref))
        assert diff == 0, f"{name} differs from {names[0]} after {sweeps} sweeps in {diff} cells"
        assert np.array_equal(impls[name].moved[:, :sweeps], m_ref), f"{name}: transfer counts differ"
    changed = float(np.count_nonzero(h_ref != h0)) / h0.size
    return (f"{', '.join(names[1:])} bit-identical to {names[0]} after {sweeps} sweeps "
            f"(heights and per-sweep transfer counts; {changed:.0%} of cells changed)"), seconds


def close_all(impls: dict) -> None:
    """Free the fields of the Taichi implementations."""
    for impl in impls.values():
        if isinstance(impl, TaichiSlip):
            impl.close()


def time_sweeps(impl, sweeps: int) -> float:
    """Wall time of ``sweeps`` sweeps from the initial field."""
    impl.reset()
    t0 = time.perf_counter()
    impl.sweeps(sweeps)
    return time.perf_counter() - t0


def interleaved_best(impls: dict, plan: dict) -> dict:
    """Best seconds per sweep of each implementation; ``plan[name] = (sweeps, reps)``. The repetitions are
    interleaved, so that a burst of load elsewhere hits every implementation."""
    best = {name: math.inf for name in impls}
    for rep in range(max(reps for _, reps in plan.values())):
        for name, impl in impls.items():
            sweeps, reps = plan[name]
            if rep < reps:
                best[name] = min(best[name], time_sweeps(impl, sweeps) / sweeps)
    return best


def numpy_plan(cells: int, sweeps: int, reps: int) -> tuple[int, int]:
    """numpy is slow: about 2e6 cell updates per repetition and at most 3 repetitions."""
    return max(1, min(sweeps, int(2e6 // cells))), max(1, min(reps, 3))


def thresholds(n: int) -> tuple[int, int]:
    from agpnet_taichi import SimConfig

    return SimConfig.small_dozer(shape=(n, n), cell_size=0.05).repose_thresholds()


def bench_slippage(sizes, envs, quick: bool, reps_override: int | None, log) -> list[dict]:
    rows = []
    for n in sizes:
        ta, td = thresholds(n)
        for b in envs:
            cells = b * n * n
            if cells * SLIP_BYTES_PER_CELL > MEMORY_LIMIT:
                log(f"slippage B={b} {n}^2: skipped ({cells * SLIP_BYTES_PER_CELL / 2**30:.1f} GB estimated)")
                continue
            h0 = rough_field((b, n, n), ta)
            impls = {"taichi": TaichiSlip(h0, ta, td), "taichi-pair": TaichiSlip(h0, ta, td, pair=True)}
            if numba is not None:
                impls["numba"] = NumbaSlip(h0, ta, td)
            impls["numpy"] = NumpySlip(h0, ta, td)
            # about 5e6 cell updates per repetition, an even number of sweeps (slip_pair does two per launch)
            sweeps = max(2, min(50, int(5e6 // cells)) // 2 * 2)
            reps = reps_override or (2 if quick else (3 if cells >= 4e6 else 5))
            check, _ = check_identical(h0, impls)  # also compiles / warms every implementation
            plan = {name: (sweeps, reps) for name in impls}
            plan["numpy"] = numpy_plan(cells, sweeps, reps)
            best = interleaved_best(impls, plan)
            row = {"B": b, "n": n, "cells": cells, "sweeps": sweeps, "reps": reps, "check": check}
            row.update({name: cells / best[name] for name in impls})
            rows.append(row)
            log(f"slippage B={b:3d} {n}^2: " + "  ".join(f"{k} {row[k] / 1e6:8.1f} M/s" for k in impls)
                + f"  [{check}]")
            close_all(impls)
    return rows


# ---------------------------------------------------------------------------------------------------------
# Where the time goes: the shipped funcs on ndarrays and on fields, and the launch cost
# ---------------------------------------------------------------------------------------------------------
def random_case(rng, nb: int, nrow: int, ncol: int, ta: int, tiny: bool):
    """A rough field, a random BLADE/LOAD mask and random per-env windows; ``tiny`` puts a 1 x 1, a two-row and
    a two-column window in the first three envs."""
    h0 = rng.integers(0, 30 * ta, (nb, nrow, ncol)).astype(np.int32)
    mask = rng.choice(np.array([0, 0, 0, BLADE, LOAD], np.uint8), size=h0.shape)
    i0, j0 = rng.integers(0, nrow // 2, nb), rng.integers(0, ncol // 2, nb)
    win = np.stack([i0, np.minimum(nrow, i0 + rng.integers(1, nrow, nb)), j0,
                    np.minimum(ncol, j0 + rng.integers(1, ncol, nb))], 1).astype(np.int32)
    if tiny:
        win[0], win[1], win[2] = [5, 6, 3, 4], [0, 2, 0, ncol], [0, nrow, 7, 9]
    return h0, mask, win


def check_masked(log) -> str:
    """The shipped kernels (slip_rates + slip_apply and slip_pair, on ndarrays) and the shipped funcs on fields
    against numpy with random BLADE/LOAD masks and per-env windows of every size down to 1 x 1."""
    rng = np.random.default_rng(1)
    nb, nrow, ncol, ta, td, sweeps, trials = 6, 70, 90, 3124, 4418, 6, 4
    blank = np.zeros((nb, nrow, ncol), np.int32)
    taichi = {"shipped ndarray": TaichiSlip(blank, ta, td), "slip_pair": TaichiSlip(blank, ta, td, pair=True),
              "shipped funcs on fields": TaichiSlip(blank, ta, td, fields=True)}  # compiled once, reloaded
    for trial in range(trials):
        h0, mask, win = random_case(rng, nb, nrow, ncol, ta, tiny=trial == trials - 1)
        for impl in taichi.values():
            impl.load(h0, mask, win)
        check_identical(h0, {"numpy": NumpySlip(h0, ta, td, mask, win), **taichi}, sweeps)
    taichi["shipped funcs on fields"].close()
    msg = (f"masked check: {', '.join(taichi)} bit-identical to numpy over {sweeps} sweeps with random "
           f"BLADE/LOAD masks and per-env windows ({trials} trials, B={nb}, {nrow}x{ncol})")
    log(msg)
    return msg


def probe(sizes, envs, log) -> dict:
    """The shipped funcs on ndarrays and on fields, numba, numpy and the empty kernels on the same field,
    interleaved, best of PROBE_REPS; each checked bit for bit first."""
    result = {"masked_check": check_masked(log), "rows": []}
    for b, n in [(b, n) for n in sizes for b in envs if b * n * n <= PROBE_MAX_CELLS]:
        ta, td = thresholds(n)
        h0 = rough_field((b, n, n), ta)
        cells = b * n * n
        impls = {"shipped (ndarray)": TaichiSlip(h0, ta, td),
                 "shipped funcs on fields": TaichiSlip(h0, ta, td, fields=True)}
        if numba is not None:
            impls["numba"] = NumbaSlip(h0, ta, td)
        impls["numpy"] = NumpySlip(h0, ta, td)
        check, first_s = check_identical(h0, impls)
        impls["launch ndarray"] = TaichiSlip(h0, ta, td, empty=True)
        impls["launch fields"] = TaichiSlip(h0, ta, td, fields=True, empty=True)
        sweeps = max(2, int(2e6 // cells) // 2 * 2)
        plan = {name: (sweeps, PROBE_REPS) for name in impls}
        plan["numpy"] = numpy_plan(cells, sweeps, PROBE_REPS)
        best = interleaved_best(impls, plan)
        row = {"B": b, "n": n, "cells": cells, "sweeps": sweeps, "check": check,
               "fields_first_check_s": first_s["shipped funcs on fields"],
               "us_per_sweep": {k: 1e6 * v for k, v in best.items()},
               "rate": {k: cells / v for k, v in best.items() if not k.startswith("launch")}}
        result["rows"].append(row)
        log(f"probe B={b:3d} {n}^2: " + "  ".join(f"{k} {v / 1e6:.1f}" for k, v in row["rate"].items())
            + f" (M cell-upd/s); launch cost per sweep: ndarray {row['us_per_sweep']['launch ndarray']:.0f} us, "
            f"fields {row['us_per_sweep']['launch fields']:.0f} us; fields' first {CHECK_SWEEPS} sweeps "
            f"(compilation) {row['fields_first_check_s']:.1f} s  [{check}]")
        close_all(impls)
    return result


# ---------------------------------------------------------------------------------------------------------
# Blade legs through SoilSim.drive
# ---------------------------------------------------------------------------------------------------------
def leg_setup(n: int, cell: float = 0.05):
    """Site of n^2 cells: a flat 0.1 m layer and three Gaussian piles on the leg's line; the leg itself."""
    from agpnet_taichi import SimConfig

    cfg = SimConfig.small_dozer(shape=(n, n), cell_size=cell)
    width, height = cfg.extent
    y = height / 2
    length = min(4.0, 0.45 * width)
    x0 = 0.1 * width
    blade_x0 = x0 + cfg.machine.blade_offset
    centers = np.array([[blade_x0 + f * length, y + s] for f, s in ((0.3, 0.0), (0.55, 0.3), (0.8, -0.3))])
    start, end = np.array([x0, y, 0.0]), np.array([x0 + length, y, 0.0])
    return cfg, centers, start, end, math.ceil(length / cell - 1e-9)


LEG_VARIANTS = {"taichi": ("taichi", "ndarray"), "taichi-fields": ("taichi", "fields"), "light": ("light", "ndarray")}
"""Name -> (backend, storage) of the legs measured."""


def run_leg(variant: str, n: int, b: int, reps: int) -> float:
    """Best wall time of the leg over ``reps`` repetitions, after a short warm-up leg that compiles."""
    from agpnet_taichi import SoilSim
    from agpnet_taichi.kernels import runtime

    cfg, centers, start, end, _ = leg_setup(n)
    backend, storage = LEG_VARIANTS[variant]
    sim = SoilSim(cfg, num_envs=b, backend=backend, arch=runtime.current_arch(), storage=storage)  # main's init
    sim.set_heights(np.full(cfg.shape, 0.1))
    sim.deposit_piles(centers, np.eye(2) * 0.25**2, np.full(len(centers), 0.15))
    state = sim.get_state()
    sim.drive(start, start + np.array([4 * cfg.cell_size, 0, 0]))
    best = math.inf
    for _ in range(reps):
        sim.set_state(state)
        t0 = time.perf_counter()
        sim.drive(start, end)
        best = min(best, time.perf_counter() - t0)
    return best


def bench_legs(sizes, envs, quick: bool, reps_override: int | None, log) -> list[dict]:
    rows = []
    for n in sizes:
        for b in envs:
            mem = b * n * n * LEG_BYTES_PER_CELL
            if mem > MEMORY_LIMIT:
                log(f"leg B={b} {n}^2: skipped ({mem / 2**30:.1f} GB estimated)")
                continue
            substeps = leg_setup(n)[-1]
            reps = reps_override or (1 if quick or b * n * n >= 4e6 else 2)
            row = {"B": b, "n": n, "substeps": substeps, "reps": reps}
            for variant in LEG_VARIANTS:
                t = run_leg(variant, n, b, reps)
                row[variant], row[variant + "_s"] = substeps * b / t, t
            rows.append(row)
            log(f"leg B={b:3d} {n}^2: {substeps} sub-steps  " + "  ".join(
                f"{v} {row[v]:9.1f}/s ({row[v + '_s']:.2f} s)" for v in LEG_VARIANTS)
                + f"  ratio {row['taichi'] / row['light']:.2f}, fields {row['taichi-fields'] / row['light']:.2f}")
    return rows


# ---------------------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------------------
def _ok(value: float, target: float) -> str:
    return "yes" if value >= target else "no"


def _table(head: list[str], lines: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
    return "\n".join(out + ["| " + " | ".join(cells) + " |" for cells in lines])


def slip_table(rows: list[dict]) -> str:
    has_numba = bool(rows) and "numba" in rows[0]
    head = ["B", "grid", "cells", "Taichi rates+apply (M cell-upd/s)", "Taichi slip_pair"]
    head += ["numba"] * has_numba + ["numpy"]
    head += [f"Taichi / numba (target >= {TARGETS['numba']})"] * has_numba
    head += [f"Taichi / numpy (target >= {TARGETS['numpy']:g})"]
    lines = []
    for r in rows:
        cells = [str(r["B"]), f"{r['n']}^2", f"{r['cells']:,}", f"{r['taichi'] / 1e6:.1f}",
                 f"{r['taichi-pair'] / 1e6:.1f}"]
        cells += [f"{r['numba'] / 1e6:.1f}"] * has_numba + [f"{r['numpy'] / 1e6:.1f}"]
        if has_numba:
            q = r["taichi"] / r["numba"]
            cells.append(f"{q:.2f} ({_ok(q, TARGETS['numba'])})")
        q = r["taichi"] / r["numpy"]
        cells.append(f"{q:.1f} ({_ok(q, TARGETS['numpy'])})")
        lines.append(cells)
    return _table(head, lines)


def leg_table(rows: list[dict]) -> str:
    head = ["B", "grid", "sub-steps", "Taichi ndarray (sub-steps/s)", "Taichi fields (sub-steps/s)",
            "light (sub-steps/s)", "leg s: ndarray / fields / light",
            f"Taichi / light, ndarray / fields (target >= {TARGETS['leg_b64']:g} at B=64)"]
    lines = []
    for r in rows:
        q, qf = r["taichi"] / r["light"], r["taichi-fields"] / r["light"]
        mark = f" ({_ok(max(q, qf), TARGETS['leg_b64'])})" if r["B"] == 64 else ""
        lines.append([str(r["B"]), f"{r['n']}^2", str(r["substeps"]), f"{r['taichi']:.1f}", f"{r['taichi-fields']:.1f}",
                      f"{r['light']:.1f}", f"{r['taichi_s']:.2f} / {r['taichi-fields_s']:.2f} / {r['light_s']:.2f}",
                      f"{q:.2f} / {qf:.2f}{mark}"])
    return _table(head, lines)


def probe_table(rows: list[dict]) -> str:
    names = list(rows[0]["rate"])
    head = ["B", "grid"] + names + ["fields / ndarray"]
    head += [f"fields / numba (target >= {TARGETS['numba']})"] * ("numba" in names)
    head += [f"fields / numpy (target >= {TARGETS['numpy']:g})", "launch cost ndarray / fields (us per sweep)",
             "ndarray sweep (us)", "fields sweep (us)"]
    lines = []
    for r in rows:
        rate, us = r["rate"], r["us_per_sweep"]
        fields = rate["shipped funcs on fields"]
        cells = [str(r["B"]), f"{r['n']}^2"] + [f"{rate[k] / 1e6:.1f}" for k in names]
        cells.append(f"{fields / rate['shipped (ndarray)']:.1f}")
        if "numba" in names:
            cells.append(f"{fields / rate['numba']:.2f} ({_ok(fields / rate['numba'], TARGETS['numba'])})")
        cells += [f"{fields / rate['numpy']:.1f} ({_ok(fields / rate['numpy'], TARGETS['numpy'])})",
                  f"{us['launch ndarray']:.0f} / {us['launch fields']:.0f}", f"{us['shipped (ndarray)']:.0f}",
                  f"{us['shipped funcs on fields']:.0f}"]
        lines.append(cells)
    return _table(head, lines)


def machine_line() -> str:
    parts = [f"{os.cpu_count()} CPU cores", f"Taichi {'.'.join(map(str, ti.__version__))} CPU backend "
             f"({platform.machine()})", f"Python {platform.python_version()}", f"numpy {np.__version__}",
             f"numba {numba.__version__}" if numba is not None else "numba missing"]
    return ", ".join(parts)


def report(results: dict, log) -> None:
    log("")
    if results.get("slippage"):
        log("## Slippage: cell updates per second (cells x sweeps / s), best of the repetitions\n")
        log(slip_table(results["slippage"]) + "\n")
    if results.get("legs"):
        log("## Blade legs: sub-steps per second (sub-steps x B / s) through SoilSim.drive\n")
        log(leg_table(results["legs"]) + "\n")
    if results.get("probe", {}).get("rows"):
        log(f"## Where the time goes (M cell-updates/s, best of {PROBE_REPS}; all bit-identical)\n")
        log(probe_table(results["probe"]["rows"]) + "\n")
    log(f"total wall time {results['wall_s']:.0f} s")


# ---------------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------------
def _parse_ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="B in 1, 16 at 128^2 and 300^2, few repetitions")
    p.add_argument("--sizes", type=_parse_ints, default=None, help="grid sizes n (n x n cells), e.g. 128,300,600")
    p.add_argument("--envs", type=_parse_ints, default=None, help="batch sizes B, e.g. 1,16,64")
    p.add_argument("--reps", type=int, default=None, help="repetitions per measurement (best is reported)")
    p.add_argument("--arch", default="cpu", help="Taichi's architecture: cpu, cuda, vulkan, metal or auto (numpy "
                   "and numba stay on the CPU)")
    p.add_argument("--cpu-threads", type=int, default=None, help="ti.init(cpu_max_num_threads=...) and numba threads")
    p.add_argument("--threads", type=_parse_ints, default=None,
                   help="rerun the slippage in child processes with each CPU thread count, e.g. 1,2")
    p.add_argument("--no-slip", action="store_true", help="skip the slippage benchmark")
    p.add_argument("--no-leg", action="store_true", help="skip the blade-leg benchmark")
    p.add_argument("--probe", action="store_true", help="where the time goes in the Taichi slippage")
    p.add_argument("--json", default=None, help="also write the raw figures to this JSON file")
    args = p.parse_args(argv)
    args.sizes = args.sizes or ([128, 300] if args.quick else [128, 300, 600])
    args.envs = args.envs or ([1, 16] if args.quick else [1, 16, 64])
    return args


def main(argv=None) -> int:
    args = parse_args(argv)

    def log(msg: str) -> None:
        print(msg, flush=True)

    if numba is None:
        log("numba is not installed: the numba baseline is skipped. Install it with  pip install -e .[bench]")
    elif args.cpu_threads:
        numba.set_num_threads(args.cpu_threads)
    if args.threads:
        return thread_sweep(args, log)

    from agpnet_taichi.kernels import runtime

    runtime.init(args.arch, args.cpu_threads)
    log(f"# machine: {machine_line()}; Taichi on {runtime.current_arch()}; cpu threads: "
        f"{args.cpu_threads or 'default'}; load average at start: {os.getloadavg()[0]:.2f}")
    t_start = time.perf_counter()
    results: dict = {"machine": machine_line(), "argv": sys.argv[1:], "load_average_start": os.getloadavg()}
    if not args.no_slip:
        results["slippage"] = bench_slippage(args.sizes, args.envs, args.quick, args.reps, log)
    if not args.no_leg:
        results["legs"] = bench_legs(args.sizes, args.envs, args.quick, args.reps, log)
    if args.probe:
        results["probe"] = probe(args.sizes, args.envs, log)
    results["wall_s"] = time.perf_counter() - t_start
    results["load_average_end"] = os.getloadavg()
    report(results, log)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1, default=str)
    return 0


def thread_sweep(args, log) -> int:
    """Slippage only, once per thread count, each in a fresh process (Taichi initializes once per process)."""
    table = []
    for t in args.threads:
        out = f"/tmp/bench_soil_threads_{t}.json"
        cmd = [sys.executable, __file__, "--no-leg", "--cpu-threads", str(t), "--sizes", ",".join(map(str, args.sizes)),
               "--envs", ",".join(map(str, args.envs)), "--json", out]
        cmd += ["--quick"] * args.quick + ["--probe"] * args.probe + ["--no-slip"] * args.no_slip
        cmd += ["--reps", str(args.reps)] if args.reps else []
        log(f"$ {' '.join(cmd[1:])}")
        subprocess.run(cmd, check=True, env={**os.environ, "NUMBA_NUM_THREADS": str(t)})
        with open(out) as f:
            table.append((t, json.load(f)))
    if not table[0][1].get("slippage"):
        return 0
    names = [k for k in ("taichi", "taichi-pair", "numba", "numpy") if k in table[0][1]["slippage"][0]]
    lines = [[str(t), str(r["B"]), f"{r['n']}^2"] + [f"{r[k] / 1e6:.1f}" for k in names]
             + [f"{r['taichi'] / r['numba']:.2f}" if "numba" in r else "-"]
             for t, res in table for r in res["slippage"]]
    log("\n## Slippage by CPU thread count (M cell-updates/s)\n")
    log(_table(["threads", "B", "grid"] + names + ["Taichi / numba"], lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
