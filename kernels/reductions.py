"""Per-environment reductions over the height field, in 64-bit integers (exact), stamp deposition, and whole
grids written into some environments."""

import functools
from types import SimpleNamespace

import taichi as ti

from . import runtime
from .types import GRIDS, Heights, PerEnvI, Table, Totals


@functools.cache
def build(storage: str) -> SimpleNamespace:
    """This module's kernels for the state arrays of ``storage`` ("ndarray" or "fields", see types.GRIDS)."""
    g = GRIDS[storage]

    @ti.kernel
    def sum_quanta(h: g.i32, out: Totals):
        ti.loop_config(serialize=runtime.serial)
        for b, i in ti.ndrange(h.shape[0], h.shape[1]):
            row = ti.i64(0)
            for j in range(h.shape[2]):
                row += h[b, i, j]
            ti.atomic_add(out[b], row)

    @ti.kernel
    def sum_above(h: g.i32, target: g.i32, offset: ti.i32, total: Totals, cells: Totals):
        """Quanta above the target raised by ``offset`` quanta, and the number of cells above it."""
        ti.loop_config(serialize=runtime.serial)
        for b, i in ti.ndrange(h.shape[0], h.shape[1]):
            row = ti.i64(0)
            count = ti.i64(0)
            for j in range(h.shape[2]):
                excess = h[b, i, j] - target[b, i, j] - offset
                if excess > 0:
                    row += excess
                    count += 1
            ti.atomic_add(total[b], row)
            ti.atomic_add(cells[b], count)

    @ti.kernel
    def max_slope(h: g.i32, out: Table):
        """Largest |dh| / distance (in quanta per cell) to any of the 8 neighbours; out is (B, 1)."""
        nrow, ncol = h.shape[1], h.shape[2]
        inv_diag = 1.0 / ti.sqrt(2.0)
        ti.loop_config(serialize=runtime.serial)
        for b, i in ti.ndrange(h.shape[0], nrow):
            best = 0.0
            for j in range(ncol):
                c = h[b, i, j]
                if j + 1 < ncol:
                    best = ti.max(best, ti.abs(ti.cast(h[b, i, j + 1] - c, ti.f32)))
                if i + 1 < nrow:
                    best = ti.max(best, ti.abs(ti.cast(h[b, i + 1, j] - c, ti.f32)))
                    if j + 1 < ncol:
                        best = ti.max(best, ti.abs(ti.cast(h[b, i + 1, j + 1] - c, ti.f32)) * inv_diag)
                    if j > 0:
                        best = ti.max(best, ti.abs(ti.cast(h[b, i + 1, j - 1] - c, ti.f32)) * inv_diag)
            ti.atomic_max(out[b, 0], best)

    @ti.kernel
    def add_stamps(h: g.i32, stamps: Heights, place: ti.types.ndarray(dtype=ti.i32, ndim=2)):
        """Add stamp k (an integer patch) to env place[k, 0] at rows from place[k, 1], columns from place[k, 2];
        patch cells past place[k, 3] rows or place[k, 4] columns are padding."""
        ti.loop_config(serialize=runtime.serial)
        for k, ii, jj in ti.ndrange(stamps.shape[0], stamps.shape[1], stamps.shape[2]):
            if ii < place[k, 3] and jj < place[k, 4]:
                ti.atomic_add(h[place[k, 0], place[k, 1] + ii, place[k, 2] + jj], stamps[k, ii, jj])

    @ti.kernel
    def put_envs(dst: g.i32, src: Heights, envs: PerEnvI):
        """dst[envs[k]] = src[k]: the grids of some environments in one upload, the others untouched."""
        ti.loop_config(serialize=runtime.serial)
        for k, i, j in ti.ndrange(src.shape[0], src.shape[1], src.shape[2]):
            dst[envs[k], i, j] = src[k, i, j]

    return SimpleNamespace(sum_quanta=sum_quanta, sum_above=sum_above, max_slope=max_slope, add_stamps=add_stamps,
                           put_envs=put_envs)


_ND = build("ndarray")
sum_quanta = _ND.sum_quanta
sum_above = _ND.sum_above
max_slope = _ND.max_slope
add_stamps = _ND.add_stamps
put_envs = _ND.put_envs
