#!/usr/bin/env python
"""Benchmark of the soil simulator on the CPU: slippage kernels and batched blade legs.

This is a benchmark, not a test. It measures

1. slippage cell-updates per second (cells x sweeps / s) of the Taichi kernels ``kernels.slippage.slip_rates``
   and ``slip_apply``, called the way ``TaichiBackend._sweeps`` calls them (ti.ndarray buffers, full-site
   window, blade mask all zero, a rough random height field so that most cells move), against

   * a plain vectorized numpy implementation of exactly the same rule, and
   * a numba ``@njit(parallel=True)`` implementation of the same rule on int32 quanta (two flavours:
     ``numba``, with the window clamping hoisted out of the interior, the fast one, and ``numba-clamped``, a
     literal transcription of the Taichi kernel: clamped neighbours and in-window flags on every cell),

   and checks that numpy and numba give bit-identical heights, rates and transfer counts to the Taichi kernels
   after a few sweeps;

2. blade sub-steps per second of one batched blade-down leg through ``SoilSim.drive`` (flat 0.1 m layer plus a
   few Gaussian piles), for the taichi and the light backend: sub-steps = ceil(leg length / cell size), and
   sub-steps/s = sub-steps x B / seconds.

``--probe`` adds the "where the time goes" experiments on the Taichi slippage: kernel launch cost, ndarray
vs field, loop shapes, and (``--threads``) the CPU thread count. Taichi initializes once per process, so the
thread-count comparison reruns this script in child processes.

Usage::

    python scripts/bench_soil.py                  # the full run (B in 1, 16, 64; 128^2, 300^2, 600^2)
    python scripts/bench_soil.py --quick          # B in 1, 16 at 128^2 and 300^2, few repetitions
    python scripts/bench_soil.py --sizes 300 --envs 16 --probe
    python scripts/bench_soil.py --quick --threads 1,2 --no-leg

numba is a benchmark-only dependency (``pip install -e .[bench]``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time

import numpy as np

try:
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - the message is the point
    numba = None

MEMORY_LIMIT = 4 * 2**30
"""Skip a combination whose estimated memory exceeds this (bytes)."""
SLIP_BYTES_PER_CELL = 72
"""Taichi buffers (h, dst, rate, wall: 13 B), the initial field, the numpy temporaries and the numba buffers."""
LEG_BYTES_PER_CELL = 40
"""Taichi backend buffers (21 B) and the light backend's int64 heights, target and copies."""
TARGETS = {"numba": 0.8, "numpy": 5.0, "leg_b64": 10.0}
CHECK_SWEEPS = 4
"""Sweeps after which numpy and numba must equal the Taichi kernels bit for bit."""


# ---------------------------------------------------------------------------------------------------------
# The rule in numpy (reference) and numba
# ---------------------------------------------------------------------------------------------------------
NEIGHBOURS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]


def _slices(di: int, dj: int, nrow: int, ncol: int):
    """Slices of the cells a whose neighbour a + (di, dj) lies in the site, and of those neighbours."""
    ra = slice(max(0, -di), nrow - max(0, di))
    ca = slice(max(0, -dj), ncol - max(0, dj))
    rn = slice(ra.start + di, ra.stop + di)
    cn = slice(ca.start + dj, ca.stop + dj)
    return (slice(None), ra, ca), (slice(None), rn, cn)


def numpy_sweep(h: np.ndarray, ta: int, td: int):
    """One Jacobi sweep of ``kernels.slippage`` over the full site with an empty mask: returns the new heights,
    the rates and the quanta moved per env. Neighbours outside the site contribute no flow."""
    nb, nrow, ncol = h.shape
    largest = np.zeros(h.shape, np.int32)
    total = np.zeros(h.shape, np.int32)
    for di, dj in NEIGHBOURS:
        a, n = _slices(di, dj, nrow, ncol)
        thr = td if di and dj else ta
        e = h[a] - h[n]
        e -= thr
        np.maximum(e, 0, out=e)
        np.maximum(largest[a], e, out=largest[a])
        total[a] += e
    rate = np.float32(0.5) * largest.astype(np.float32)
    np.divide(rate, total.astype(np.float32), out=rate, where=total > 0)
    rate[total <= 0] = 0
    delta = np.zeros(h.shape, np.int32)
    moved = np.zeros(nb, np.int64)
    for di, dj in NEIGHBOURS:
        a, n = _slices(di, dj, nrow, ncol)
        thr = td if di and dj else ta
        d = h[a] - h[n]
        out = np.maximum(d - thr, 0).astype(np.float32)
        out *= rate[a]
        out = np.floor(out).astype(np.int32)
        inflow = np.maximum(-d - thr, 0).astype(np.float32)
        inflow *= rate[n]
        inflow = np.floor(inflow).astype(np.int32)
        delta[a] += inflow - out
        moved += out.sum(axis=(1, 2), dtype=np.int64)
    return h + delta, rate, moved


if numba is not None:

    @njit(inline="always")
    def _ex(c, n, thr):
        e = c - n - thr
        return e if e > 0 else 0

    @njit(inline="always")
    def _rate_of(largest, total):
        if total > 0:
            return np.float32(0.5) * np.float32(largest) / np.float32(total)
        return np.float32(0.0)

    @njit(inline="always")
    def _flow(e, r):
        return np.int32(math.floor(np.float32(e) * r))

    # ---- numba: interior cells without clamping, border cells with the in-site flags -------------------
    @njit(inline="always")
    def _rate_generic(src, b, i, j, nrow, ncol, ta, td):
        c = src[b, i, j]
        largest = 0
        total = 0
        for di in range(-1, 2):
            for dj in range(-1, 2):
                if di == 0 and dj == 0:
                    continue
                ni, nj = i + di, j + dj
                if 0 <= ni < nrow and 0 <= nj < ncol:
                    e = _ex(c, src[b, ni, nj], td if (di != 0 and dj != 0) else ta)
                    largest = max(largest, e)
                    total += e
        return _rate_of(largest, total)

    @njit(inline="always")
    def _apply_generic(src, rate, b, i, j, nrow, ncol, ta, td):
        c = src[b, i, j]
        r = rate[b, i, j]
        delta = 0
        out = 0
        for di in range(-1, 2):
            for dj in range(-1, 2):
                if di == 0 and dj == 0:
                    continue
                ni, nj = i + di, j + dj
                if 0 <= ni < nrow and 0 <= nj < ncol:
                    thr = td if (di != 0 and dj != 0) else ta
                    n = src[b, ni, nj]
                    o = _flow(_ex(c, n, thr), r)
                    delta += _flow(_ex(n, c, thr), rate[b, ni, nj]) - o
                    out += o
        return delta, out

    @njit(parallel=True)
    def numba_rates(src, ta, td, rate):
        nb, nrow, ncol = src.shape
        for t in prange(nb * nrow):
            b, i = t // nrow, t % nrow
            if i == 0 or i == nrow - 1:
                for j in range(ncol):
                    rate[b, i, j] = _rate_generic(src, b, i, j, nrow, ncol, ta, td)
                continue
            up, mid, dn = src[b, i - 1], src[b, i], src[b, i + 1]
            rate[b, i, 0] = _rate_generic(src, b, i, 0, nrow, ncol, ta, td)
            for j in range(1, ncol - 1):
                c = mid[j]
                e0 = _ex(c, up[j - 1], td)
                e1 = _ex(c, up[j], ta)
                e2 = _ex(c, up[j + 1], td)
                e3 = _ex(c, mid[j - 1], ta)
                e4 = _ex(c, mid[j + 1], ta)
                e5 = _ex(c, dn[j - 1], td)
                e6 = _ex(c, dn[j], ta)
                e7 = _ex(c, dn[j + 1], td)
                largest = max(max(max(e0, e1), max(e2, e3)), max(max(e4, e5), max(e6, e7)))
                total = e0 + e1 + e2 + e3 + e4 + e5 + e6 + e7
                rate[b, i, j] = _rate_of(largest, total)
            rate[b, i, ncol - 1] = _rate_generic(src, b, i, ncol - 1, nrow, ncol, ta, td)

    @njit(inline="always")
    def _pair(c, n, r, rn, thr):
        o = _flow(_ex(c, n, thr), r)
        return _flow(_ex(n, c, thr), rn) - o, o

    @njit(parallel=True)
    def numba_apply(src, rate, ta, td, dst, row_out):
        nb, nrow, ncol = src.shape
        for t in prange(nb * nrow):
            b, i = t // nrow, t % nrow
            acc = 0
            if i == 0 or i == nrow - 1:
                for j in range(ncol):
                    d, o = _apply_generic(src, rate, b, i, j, nrow, ncol, ta, td)
                    dst[b, i, j] = src[b, i, j] + d
                    acc += o
                row_out[t] = acc
                continue
            up, mid, dn = src[b, i - 1], src[b, i], src[b, i + 1]
            rup, rmid, rdn = rate[b, i - 1], rate[b, i], rate[b, i + 1]
            for j in (0, ncol - 1):
                d, o = _apply_generic(src, rate, b, i, j, nrow, ncol, ta, td)
                dst[b, i, j] = src[b, i, j] + d
                acc += o
            for j in range(1, ncol - 1):
                c = mid[j]
                r = rmid[j]
                d0, o0 = _pair(c, up[j - 1], r, rup[j - 1], td)
                d1, o1 = _pair(c, up[j], r, rup[j], ta)
                d2, o2 = _pair(c, up[j + 1], r, rup[j + 1], td)
                d3, o3 = _pair(c, mid[j - 1], r, rmid[j - 1], ta)
                d4, o4 = _pair(c, mid[j + 1], r, rmid[j + 1], ta)
                d5, o5 = _pair(c, dn[j - 1], r, rdn[j - 1], td)
                d6, o6 = _pair(c, dn[j], r, rdn[j], ta)
                d7, o7 = _pair(c, dn[j + 1], r, rdn[j + 1], td)
                dst[b, i, j] = c + d0 + d1 + d2 + d3 + d4 + d5 + d6 + d7
                acc += o0 + o1 + o2 + o3 + o4 + o5 + o6 + o7
            row_out[t] = acc

    # ---- numba-clamped: a literal transcription of kernels/slippage.py (after ti.static unrolling) -------
    @njit(inline="always")
    def _ec(src, b, i, j, ni, nj, thr, inside):
        return _ex(src[b, i, j], src[b, ni, nj], thr) if inside else 0

    @njit(inline="always")
    def _oc(src, rate, b, i, j, ni, nj, thr, inside, r):
        """(inflow - outflow, outflow) of cell (i, j) with its clamped neighbour (ni, nj)."""
        o = _flow(_ec(src, b, i, j, ni, nj, thr, inside), r)
        return _flow(_ec(src, b, ni, nj, i, j, thr, inside), rate[b, ni, nj]) - o, o

    @njit(parallel=True)
    def numba_clamped_rates(src, ta, td, rate):
        nb, nrow, ncol = src.shape
        for t in prange(nb * nrow):
            b, i = t // nrow, t % nrow
            for j in range(ncol):
                im, ip, jm, jp = max(i - 1, 0), min(i + 1, nrow - 1), max(j - 1, 0), min(j + 1, ncol - 1)
                iu, id_, jl, jr = i - 1 >= 0, i + 1 < nrow, j - 1 >= 0, j + 1 < ncol
                e0 = _ec(src, b, i, j, im, jm, td, iu and jl)
                e1 = _ec(src, b, i, j, im, j, ta, iu)
                e2 = _ec(src, b, i, j, im, jp, td, iu and jr)
                e3 = _ec(src, b, i, j, i, jm, ta, jl)
                e4 = _ec(src, b, i, j, i, jp, ta, jr)
                e5 = _ec(src, b, i, j, ip, jm, td, id_ and jl)
                e6 = _ec(src, b, i, j, ip, j, ta, id_)
                e7 = _ec(src, b, i, j, ip, jp, td, id_ and jr)
                largest = max(max(max(e0, e1), max(e2, e3)), max(max(e4, e5), max(e6, e7)))
                total = e0 + e1 + e2 + e3 + e4 + e5 + e6 + e7
                rate[b, i, j] = _rate_of(largest, total)

    @njit(parallel=True)
    def numba_clamped_apply(src, rate, ta, td, dst, row_out):
        nb, nrow, ncol = src.shape
        for t in prange(nb * nrow):
            b, i = t // nrow, t % nrow
            acc = 0
            for j in range(ncol):
                im, ip, jm, jp = max(i - 1, 0), min(i + 1, nrow - 1), max(j - 1, 0), min(j + 1, ncol - 1)
                iu, id_, jl, jr = i - 1 >= 0, i + 1 < nrow, j - 1 >= 0, j + 1 < ncol
                r = rate[b, i, j]
                d0, o0 = _oc(src, rate, b, i, j, im, jm, td, iu and jl, r)
                d1, o1 = _oc(src, rate, b, i, j, im, j, ta, iu, r)
                d2, o2 = _oc(src, rate, b, i, j, im, jp, td, iu and jr, r)
                d3, o3 = _oc(src, rate, b, i, j, i, jm, ta, jl, r)
                d4, o4 = _oc(src, rate, b, i, j, i, jp, ta, jr, r)
                d5, o5 = _oc(src, rate, b, i, j, ip, jm, td, id_ and jl, r)
                d6, o6 = _oc(src, rate, b, i, j, ip, j, ta, id_, r)
                d7, o7 = _oc(src, rate, b, i, j, ip, jp, td, id_ and jr, r)
                dst[b, i, j] = src[b, i, j] + d0 + d1 + d2 + d3 + d4 + d5 + d6 + d7
                acc += o0 + o1 + o2 + o3 + o4 + o5 + o6 + o7
            row_out[t] = acc


class NumbaSlip:
    """Ping-pong buffers and the two passes of one numba flavour."""

    def __init__(self, h0: np.ndarray, ta: int, td: int, clamped: bool = False):
        self.h0, self.ta, self.td = h0, ta, td
        self.rates, self.apply = (numba_clamped_rates, numba_clamped_apply) if clamped else (numba_rates, numba_apply)
        self.a, self.b = h0.copy(), np.empty_like(h0)
        self.rate = np.zeros(h0.shape, np.float32)
        self.row_out = np.zeros(h0.shape[0] * h0.shape[1], np.int64)
        self.moved = np.zeros(h0.shape[0], np.int64)

    def reset(self):
        self.a[...] = self.h0

    def sweeps(self, n: int):
        for _ in range(n):
            self.rates(self.a, self.ta, self.td, self.rate)
            self.apply(self.a, self.rate, self.ta, self.td, self.b, self.row_out)
            self.moved = self.row_out.reshape(self.h0.shape[:2]).sum(axis=1)
            self.a, self.b = self.b, self.a

    def heights(self):
        return self.a


class NumpySlip:
    def __init__(self, h0: np.ndarray, ta: int, td: int):
        self.h0, self.ta, self.td = h0, ta, td
        self.h, self.rate, self.moved = h0.copy(), None, None

    def reset(self):
        self.h = self.h0.copy()

    def sweeps(self, n: int):
        for _ in range(n):
            self.h, self.rate, self.moved = numpy_sweep(self.h, self.ta, self.td)

    def heights(self):
        return self.h


# ---------------------------------------------------------------------------------------------------------
# Taichi
# ---------------------------------------------------------------------------------------------------------
class TaichiSlip:
    """The shipped kernels on ti.ndarray buffers, called as ``TaichiBackend._sweeps`` calls them.

    ``pair=False``: ``slip_rates`` then ``slip_apply`` per sweep, ping-ponging the buffers (the brief's
    two-pass call). ``pair=True``: ``slip_pair`` (two sweeps in one launch, h -> scratch -> h) where the
    kernels module has it, and one rates/apply/copy for an odd last sweep, as the current ``_sweeps`` does.
    """

    def __init__(self, h0: np.ndarray, ta: int, td: int, pair: bool = False):
        from agpnet_taichi.kernels import slippage as slip_k

        self.k, self.pair = slip_k, pair
        nb, nrow, ncol = h0.shape
        self.h0, self.ta, self.td = h0, ta, td
        self.h = ti.ndarray(ti.i32, h0.shape)
        self.scratch = ti.ndarray(ti.i32, h0.shape)
        self.rate = ti.ndarray(ti.f32, h0.shape)
        self.wall = ti.ndarray(ti.u8, h0.shape)
        self.counts = ti.ndarray(ti.i64, (nb, 32))
        self.window = np.tile(np.array([0, nrow, 0, ncol], np.int32), (nb, 1))
        self.extent = (nrow, ncol)
        self.wall.fill(0)
        self.reset()

    def reset(self):
        self.h.from_numpy(self.h0)
        self.counts.fill(0)

    def sweeps(self, n: int):
        k, (wh, ww), ta, td = self.k, self.extent, self.ta, self.td
        if self.pair:
            for s in range(0, n - 1, 2):
                k.slip_pair(self.h, self.scratch, self.wall, self.rate, self.window, wh, ww, ta, td, self.counts,
                            s % 32)
            if n % 2:
                k.slip_rates(self.h, self.wall, self.window, wh, ww, ta, td, self.rate)
                k.slip_apply(self.h, self.scratch, self.wall, self.rate, self.window, wh, ww, ta, td, self.counts,
                             (n - 1) % 32)
                k.copy_window(self.scratch, self.h, self.window, wh, ww)
        else:
            src, dst = self.h, self.scratch
            for s in range(n):
                k.slip_rates(src, self.wall, self.window, wh, ww, ta, td, self.rate)
                k.slip_apply(src, dst, self.wall, self.rate, self.window, wh, ww, ta, td, self.counts, s % 32)
                src, dst = dst, src
            if n % 2:  # as _sweeps does: the result always ends in self.h
                k.copy_window(self.scratch, self.h, self.window, wh, ww)
        ti.sync()

    def heights(self):
        return self.h.to_numpy()

    @property
    def moved(self):
        return self.counts.to_numpy()


def rough_field(shape: tuple[int, int, int], ta: int, seed: int = 0) -> np.ndarray:
    """Uniform random heights in [0, 30 thr) quanta: most cells are over-steep towards some neighbour, and stay
    so for many sweeps."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, 30 * ta, size=shape, dtype=np.int32)


def best_time(impl, sweeps: int, reps: int) -> float:
    """Best wall time of ``sweeps`` sweeps from the initial field over ``reps`` repetitions."""
    best = math.inf
    for _ in range(reps):
        impl.reset()
        t0 = time.perf_counter()
        impl.sweeps(sweeps)
        best = min(best, time.perf_counter() - t0)
    return best


def check_identical(h0: np.ndarray, ta: int, td: int, impls: dict) -> str:
    """Run CHECK_SWEEPS sweeps from h0 in every implementation; assert bit-identical heights (and rates and
    transfer counts of the last sweep for numpy/numba against each other and Taichi's counts)."""
    ref = impls["taichi"]
    ref.reset()
    ref.sweeps(CHECK_SWEEPS)
    h_ref = ref.heights()
    counts = ref.counts.to_numpy()[:, CHECK_SWEEPS - 1]
    assert not np.array_equal(h_ref, h0), "the check field did not move"
    assert h_ref.sum(dtype=np.int64) == h0.sum(dtype=np.int64), "Taichi lost mass"
    lines = []
    for name, impl in impls.items():
        if name == "taichi":
            continue
        impl.reset()
        impl.sweeps(CHECK_SWEEPS)
        h = impl.heights()
        same = np.array_equal(h, h_ref)
        diff = int(np.count_nonzero(h != h_ref))
        assert same, f"{name} differs from Taichi after {CHECK_SWEEPS} sweeps in {diff} cells"
        assert np.array_equal(impl.moved, counts), f"{name} transfer counts differ from Taichi"
        lines.append(f"{name}=taichi")
    moved_frac = float(np.count_nonzero(h_ref != h0)) / h0.size
    return f"bit-identical after {CHECK_SWEEPS} sweeps ({', '.join(lines)}; {moved_frac:.0%} of cells changed)"


def bench_slippage(sizes, envs, quick: bool, reps_override: int | None, log) -> list[dict]:
    from agpnet_taichi import SimConfig

    rows = []
    for n in sizes:
        cfg = SimConfig.small_dozer(shape=(n, n), cell_size=0.05)
        ta, td = cfg.repose_thresholds()
        for b in envs:
            cells = b * n * n
            mem = cells * SLIP_BYTES_PER_CELL
            if mem > MEMORY_LIMIT:
                log(f"slippage B={b} {n}^2: skipped ({mem / 2**30:.1f} GB estimated)")
                continue
            h0 = rough_field((b, n, n), ta)
            impls = {"taichi": TaichiSlip(h0, ta, td)}
            if numba is not None:
                impls["numba"] = NumbaSlip(h0, ta, td)
                impls["numba-clamped"] = NumbaSlip(h0, ta, td, clamped=True)
            impls["numpy"] = NumpySlip(h0, ta, td)
            # sweeps per repetition: about 5e6 cell updates (at least 2 sweeps); fewer repetitions when big
            sweeps = max(2, min(50, int(5e6 // cells)))
            reps = reps_override or (2 if quick else (3 if cells >= 4e6 else 5))
            check = check_identical(h0, ta, td, impls)  # also compiles / warms every implementation
            row = {"B": b, "n": n, "cells": cells, "sweeps": sweeps, "reps": reps, "check": check}
            for name, impl in impls.items():
                impl_sweeps = sweeps if name != "numpy" else max(1, min(sweeps, int(2e6 // cells) or 1))
                impl_reps = reps if name != "numpy" else max(1, min(reps, 3))
                t = best_time(impl, impl_sweeps, impl_reps)
                row[name] = cells * impl_sweeps / t
            rows.append(row)
            log(f"slippage B={b:3d} {n}^2: " + "  ".join(
                f"{k} {row[k] / 1e6:8.1f} M/s" for k in impls) + f"  [{check}]")
            del impls
    return rows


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


def run_leg(backend: str, n: int, b: int, reps: int) -> float:
    from agpnet_taichi import SoilSim

    cfg, centers, start, end, _ = leg_setup(n)
    sim = SoilSim(cfg, num_envs=b, backend=backend, arch="cpu")
    sim.set_heights(np.full(cfg.shape, 0.1))
    sim.deposit_piles(centers, np.eye(2) * 0.25**2, np.full(len(centers), 0.15))
    state = sim.get_state()
    # warm-up (compiles the kernels): a short leg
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
            _, _, _, _, substeps = leg_setup(n)
            reps = reps_override or (1 if quick or b * n * n >= 4e6 else 2)
            row = {"B": b, "n": n, "substeps": substeps, "reps": reps}
            for backend in ("taichi", "light"):
                t = run_leg(backend, n, b, reps)
                row[backend] = substeps * b / t
                row[backend + "_s"] = t
            rows.append(row)
            log(f"leg B={b:3d} {n}^2: {substeps} sub-steps  taichi {row['taichi']:9.1f}/s ({row['taichi_s']:.2f} s)  "
                f"light {row['light']:9.1f}/s ({row['light_s']:.2f} s)  ratio {row['taichi'] / row['light']:.2f}")
    return rows


# ---------------------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------------------
def _ok(value: float, target: float) -> str:
    return "yes" if value >= target else "no"


def slip_table(rows: list[dict]) -> str:
    has_numba = bool(rows) and "numba" in rows[0]
    head = "| B | grid | cells | Taichi (M cell-upd/s) |"
    sep = "|---:|---:|---:|---:|"
    if has_numba:
        head += " numba | numba-clamped |"
        sep += "---:|---:|"
    head += " numpy |"
    sep += "---:|"
    if has_numba:
        head += f" Taichi / numba (target >= {TARGETS['numba']}) | Taichi / numba-clamped |"
        sep += "---:|---:|"
    head += f" Taichi / numpy (target >= {TARGETS['numpy']:g}) |"
    sep += "---:|"
    out = [head, sep]
    for r in rows:
        line = f"| {r['B']} | {r['n']}^2 | {r['cells']:,} | {r['taichi'] / 1e6:.1f} |"
        if has_numba:
            line += f" {r['numba'] / 1e6:.1f} | {r['numba-clamped'] / 1e6:.1f} |"
        line += f" {r['numpy'] / 1e6:.1f} |"
        if has_numba:
            q = r["taichi"] / r["numba"]
            line += f" {q:.2f} ({_ok(q, TARGETS['numba'])}) | {r['taichi'] / r['numba-clamped']:.2f} |"
        q = r["taichi"] / r["numpy"]
        line += f" {q:.1f} ({_ok(q, TARGETS['numpy'])}) |"
        out.append(line)
    return "\n".join(out)


def leg_table(rows: list[dict]) -> str:
    out = [f"| B | grid | sub-steps | Taichi (sub-steps/s) | Taichi leg (s) | light (sub-steps/s) | light leg (s) | "
           f"Taichi / light (target >= {TARGETS['leg_b64']:g} at B=64) |",
           "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        q = r["taichi"] / r["light"]
        mark = f" ({_ok(q, TARGETS['leg_b64'])})" if r["B"] == 64 else ""
        out.append(f"| {r['B']} | {r['n']}^2 | {r['substeps']} | {r['taichi']:.1f} | {r['taichi_s']:.2f} | "
                   f"{r['light']:.1f} | {r['light_s']:.2f} | {q:.2f}{mark} |")
    return "\n".join(out)


def machine_line() -> str:
    import taichi as ti

    parts = [f"{os.cpu_count()} CPU cores", f"Taichi {'.'.join(map(str, ti.__version__))} CPU backend "
             f"({platform.machine()})", f"Python {platform.python_version()}", f"numpy {np.__version__}"]
    parts.append(f"numba {numba.__version__}" if numba is not None else "numba missing")
    return ", ".join(parts)


def _parse_ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="B in 1, 16 at 128^2 and 300^2, few repetitions")
    p.add_argument("--sizes", type=_parse_ints, default=None, help="grid sizes n (n x n cells), e.g. 128,300,600")
    p.add_argument("--envs", type=_parse_ints, default=None, help="batch sizes B, e.g. 1,16,64")
    p.add_argument("--reps", type=int, default=None, help="repetitions per measurement (best is reported)")
    p.add_argument("--cpu-threads", type=int, default=None, help="ti.init(cpu_max_num_threads=...) and numba threads")
    p.add_argument("--threads", type=_parse_ints, default=None,
                   help="rerun the slippage in child processes with each CPU thread count, e.g. 1,2")
    p.add_argument("--no-slip", action="store_true", help="skip the slippage benchmark")
    p.add_argument("--no-leg", action="store_true", help="skip the blade-leg benchmark")
    p.add_argument("--probe", action="store_true", help="where the time goes in the Taichi slippage")
    p.add_argument("--json", default=None, help="also write the raw figures to this JSON file")
    args = p.parse_args(argv)

    sizes = args.sizes or ([128, 300] if args.quick else [128, 300, 600])
    envs = args.envs or ([1, 16] if args.quick else [1, 16, 64])

    def log(msg: str) -> None:
        print(msg, flush=True)

    if numba is None:
        log("numba is not installed: the numba baselines are skipped. Install them with  pip install -e .[bench]")
    elif args.cpu_threads:
        numba.set_num_threads(args.cpu_threads)

    if args.threads:
        return thread_sweep(args, sizes, envs, log)

    from agpnet_taichi.kernels import runtime

    runtime.init("cpu", args.cpu_threads)
    log(f"# machine: {machine_line()}; cpu threads: {args.cpu_threads or 'default'}")
    t_start = time.perf_counter()
    results: dict = {"machine": machine_line(), "argv": sys.argv[1:]}
    if not args.no_slip:
        results["slippage"] = bench_slippage(sizes, envs, args.quick, args.reps, log)
    if not args.no_leg:
        results["legs"] = bench_legs(sizes, envs, args.quick, args.reps, log)
    if args.probe:
        results["probe"] = probe(sizes, envs, log)
    results["wall_s"] = time.perf_counter() - t_start

    log("")
    if results.get("slippage"):
        log("## Slippage: cell updates per second (cells x sweeps / s), best of the repetitions\n")
        log(slip_table(results["slippage"]))
        log("")
    if results.get("legs"):
        log("## Blade legs: sub-steps per second (sub-steps x B / s) through SoilSim.drive\n")
        log(leg_table(results["legs"]))
        log("")
    log(f"total wall time {results['wall_s']:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1, default=str)
    return 0


def thread_sweep(args, sizes, envs, log) -> int:
    """Slippage only, once per thread count, each in a fresh process (Taichi initializes once per process)."""
    table = []
    for t in args.threads:
        cmd = [sys.executable, __file__, "--no-leg", "--cpu-threads", str(t), "--sizes", ",".join(map(str, sizes)),
               "--envs", ",".join(map(str, envs)), "--json", f"/tmp/bench_soil_threads_{t}.json"]
        if args.quick:
            cmd.append("--quick")
        if args.reps:
            cmd += ["--reps", str(args.reps)]
        if args.probe:
            cmd.append("--probe")
        log(f"$ {' '.join(cmd[1:])}")
        subprocess.run(cmd, check=True, env={**os.environ, "NUMBA_NUM_THREADS": str(t)})
        with open(f"/tmp/bench_soil_threads_{t}.json") as f:
            table.append((t, json.load(f)))
    log("\n## Slippage by CPU thread count (M cell-updates/s)\n")
    names = [k for k in ("taichi", "numba", "numba-clamped", "numpy") if k in table[0][1]["slippage"][0]]
    log("| threads | B | grid | " + " | ".join(names) + " | Taichi / numba |")
    log("|---:|---:|---:|" + "---:|" * len(names) + "---:|")
    for t, res in table:
        for r in res["slippage"]:
            ratio = f"{r['taichi'] / r['numba']:.2f}" if "numba" in r else "-"
            log(f"| {t} | {r['B']} | {r['n']}^2 | " + " | ".join(f"{r[k] / 1e6:.1f}" for k in names) + f" | {ratio} |")
    return 0


def probe(sizes, envs, log) -> list[dict]:
    from bench_soil_probe import run_probe  # noqa: F401  (filled in below)

    return run_probe(sizes, envs, log)


if __name__ == "__main__":
    sys.exit(main())
