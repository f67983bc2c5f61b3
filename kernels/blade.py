"""The blade sub-step: the blade advances by at most one cell; soil above its cutting edge in the swept cells
is cut and carried one cell ahead; over-capacity soil in front of it spills as particles.

Blade table rows, one per env (f32): [cx, cy, fx, fy, advance, ref_x, ref_y, active]: the cutting edge's centre,
the unit heading, the distance advanced in this sub-step, the machine's reference point (over the tracks) and
whether the blade grades in this sub-step. Lateral unit vector l = (-fy, fx).
"""

import functools
from types import SimpleNamespace

import taichi as ti

from . import runtime
from .particles import advance_pass, alloc_slot, deposit_pass, emit
from .slippage import NO_CHANGE, border_pass, fill_pass, steep, touch
from .types import (BLADE, BLADE_COLUMNS, COL_ACTIVE, COL_ADVANCE, COL_CX, COL_CY, COL_FX, COL_FY, COL_REF_X, COL_REF_Y,
                    GRIDS, I_BLADE_Q, I_MAX_CUT_Q, I_THR_AXIS, I_THR_DIAG, LOAD, R_CAPACITY, R_CELL_VOLUME, R_DX,
                    R_EMPTY_SPEED, R_FRICTION, R_GRAVITY, R_HALF_WIDTH, R_LOAD_HALF_WIDTH, R_LOAD_LENGTH,
                    R_LOADED_SPEED, R_PARTICLE_DT, R_QUANTUM, R_SPILL_SPEED, Counts, Ints, ParticleInts, Particles,
                    PerEnvF, PerEnvI, PlanTables, PlanWindows, Reals, Spans, Stamps, Table, Totals, Windows)

WALL_DEPTH = 1.5
"""Thickness of the blade wall behind the edge, in cells: enough to block 8-neighbour flow at any angle."""
FRONT_DEPTH = 1.5
"""Depth of the strip in front of the blade whose soil can spill over its top, in cells."""


@ti.func
def edge_of(blade: ti.template(), b):
    """Env b's cutting edge (cx, cy, fx, fy), read once per env or row: a loop that writes the heights would
    otherwise read the blade table again for every cell (the compiler cannot tell the two arrays apart)."""
    return ti.math.vec4(blade[b, COL_CX], blade[b, COL_CY], blade[b, COL_FX], blade[b, COL_FY])


@ti.func
def blade_frame(edge, i, j, dx):
    """(v, u): the cell centre's distance ahead of the cutting edge ``edge_of`` and to the side of its centre."""
    px = (j + 0.5) * dx - edge[0]
    py = (i + 0.5) * dx - edge[1]
    return px * edge[2] + py * edge[3], -px * edge[3] + py * edge[2]


@ti.func
def edge_floor_pass(h: ti.template(), blade: ti.template(), dx, max_cut_q, floor_q: ti.template()):
    """The lowest cutting-edge height the tracks allow: the ground under the reference point less the
    machine's cut depth."""
    nrow, ncol = h.shape[1], h.shape[2]
    ti.loop_config(serialize=runtime.serial)
    for b in range(h.shape[0]):
        i = ti.math.clamp(ti.cast(ti.floor(blade[b, COL_REF_Y] / dx), ti.i32), 0, nrow - 1)
        j = ti.math.clamp(ti.cast(ti.floor(blade[b, COL_REF_X] / dx), ti.i32), 0, ncol - 1)
        floor_q[b] = h[b, i, j] - max_cut_q


@ti.func
def region_pass(blade: ti.template(), win: ti.template(), region: ti.template(), dx, half_width, load_half_width,
                front_length):
    """Each env's blade region (B, 4) [i0, i1, j0, j1): the cells of its window within a cell of the rectangle
    v in [-WALL_DEPTH dx, max(front_length, FRONT_DEPTH dx)], |u| <= max(load_half_width, half_width + dx / 2),
    which holds every cell the blade marks, cuts, loads or spills from. The passes that look for those cells visit
    the region, about half the window (which also holds the slippage's margin), in the window's order."""
    ti.loop_config(serialize=runtime.serial)
    for b in range(blade.shape[0]):
        behind, ahead = WALL_DEPTH * dx, ti.max(front_length, FRONT_DEPTH * dx)
        side = ti.max(load_half_width, half_width + 0.5 * dx)
        fx, fy = blade[b, COL_FX], blade[b, COL_FY]
        mx, my = blade[b, COL_CX] + 0.5 * (ahead - behind) * fx, blade[b, COL_CY] + 0.5 * (ahead - behind) * fy
        ex = 0.5 * (ahead + behind) * ti.abs(fx) + side * ti.abs(fy)
        ey = 0.5 * (ahead + behind) * ti.abs(fy) + side * ti.abs(fx)
        i0 = ti.max(win[b, 0], ti.cast(ti.floor((my - ey) / dx), ti.i32) - 1)
        i1 = ti.min(win[b, 1], ti.cast(ti.floor((my + ey) / dx), ti.i32) + 2)
        j0 = ti.max(win[b, 2], ti.cast(ti.floor((mx - ex) / dx), ti.i32) - 1)
        j1 = ti.min(win[b, 3], ti.cast(ti.floor((mx + ex) / dx), ti.i32) + 2)
        active = blade[b, COL_ACTIVE] > 0 and i0 < i1 and j0 < j1
        region[b, 0], region[b, 1] = i0, ti.select(active, i1, i0)
        region[b, 2], region[b, 3] = j0, ti.select(active, j1, j0)


@ti.func
def unmark_pass(h: ti.template(), wall: ti.template(), old: ti.template(), region: ti.template(), wh, thr_axis,
                thr_diag, stamp: ti.template(), spans: ti.template(), last_sweep):
    """Clear the marks of the last sub-step's blade region ``old`` outside this one's, each cleared mark of a
    steep cell (``slippage.steep``) a change of sweep ``last_sweep`` for the slippage (``slippage.touch``): the
    mask is zero outside the blade region."""
    ti.loop_config(serialize=runtime.serial)
    for b, ii in ti.ndrange(wall.shape[0], wh):
        i = old[b, 0] + ii
        if i < old[b, 1]:
            lo, hi = NO_CHANGE
            row_in = region[b, 0] <= i < region[b, 1]
            for j in range(old[b, 2], old[b, 3]):
                if wall[b, i, j] != 0 and not (row_in and region[b, 2] <= j < region[b, 3]):
                    wall[b, i, j] = ti.u8(0)
                    if steep(h, b, i, j, thr_axis, thr_diag):
                        lo, hi = ti.min(lo, j), ti.max(hi, j)
            if lo <= hi:
                touch(stamp, spans, b, i, lo, hi, last_sweep)


@ti.func
def cut_pass(h: ti.template(), target: ti.template(), wall: ti.template(), blade: ti.template(),
             region: ti.template(), wh, dx, half_width, load_half_width, front_length, floor_q: ti.template(),
             thr_axis, thr_diag, stamp: ti.template(), spans: ti.template(), last_sweep):
    """Mark the blade (BLADE) and the load it carries (LOAD), and move the soil above the edge in the swept
    band (-advance, 0] one cell ahead; every height that changes, and every mark that changes at a steep cell
    (``slippage.steep``), is a change of sweep ``last_sweep`` for the slippage. The next sub-step's
    ``unmark_pass`` clears the marks left outside its region, and the leg's ``unmark`` the last, so the mask is
    zero elsewhere."""
    nrow, ncol = h.shape[1], h.shape[2]
    ti.loop_config(serialize=runtime.serial)
    for b, ii in ti.ndrange(h.shape[0], wh):
        i = region[b, 0] + ii
        if i < region[b, 1]:
            edge, d = edge_of(blade, b), blade[b, COL_ADVANCE]
            lo, hi = NO_CHANGE
            for j in range(region[b, 2], region[b, 3]):
                v, u = blade_frame(edge, i, j, dx)
                on_blade = ti.abs(u) <= half_width
                mark = 0
                if on_blade and -WALL_DEPTH * dx < v <= 0:
                    mark = BLADE
                elif ti.abs(u) <= load_half_width and 0 < v <= front_length:
                    mark = LOAD
                changed = False
                if wall[b, i, j] != mark:
                    changed = steep(h, b, i, j, thr_axis, thr_diag)
                wall[b, i, j] = ti.cast(mark, ti.u8)
                if on_blade and -d < v <= 0:
                    edge_q = ti.max(target[b, i, j], floor_q[b])
                    here = h[b, i, j]
                    if here > edge_q:
                        fx, fy = edge[2], edge[3]
                        tx = edge[0] - u * fy + dx * fx
                        ty = edge[1] + u * fx + dx * fy
                        ti_ = ti.math.clamp(ti.cast(ti.floor(ty / dx), ti.i32), 0, nrow - 1)
                        tj = ti.math.clamp(ti.cast(ti.floor(tx / dx), ti.i32), 0, ncol - 1)
                        tv, tu = blade_frame(edge, ti_, tj, dx)
                        # At the site's border the cell ahead may be clamped into the band: the soil stays.
                        if not (ti.abs(tu) <= half_width and -d < tv <= 0):
                            h[b, i, j] = edge_q
                            ti.atomic_add(h[b, ti_, tj], here - edge_q)
                            touch(stamp, spans, b, ti_, tj, tj, last_sweep)
                            changed = True
                if changed:
                    lo, hi = ti.min(lo, j), ti.max(hi, j)
            if lo <= hi:
                touch(stamp, spans, b, i, lo, hi, last_sweep)


@ti.func
def load_and_spill_pass(h: ti.template(), target: ti.template(), blade: ti.template(), region: ti.template(),
                        dx, q, half_width, load_half_width, blade_q, front_length, floor_q: ti.template(),
                        cell_volume, capacity, empty_speed, loaded_speed, spill_speed, thr_axis,
                        parts: ti.template(), quanta: ti.template(), state: ti.template(), cursor: ti.template(),
                        dt: ti.template(), elapsed: ti.template(), spilled: ti.template(), stamp: ti.template(),
                        spans: ti.template(), last_sweep):
    """Per env, serially over its blade region (``region_pass``): the load ahead of the blade sets the forward
    speed and the sub-step's duration; soil leaves the load as particles: sideways past the blade's ends, and over
    the top where the front strip stands above the blade; each cell that loses soil is a change of sweep
    ``last_sweep`` for the slippage."""
    ti.loop_config(serialize=runtime.serial)
    for b in range(h.shape[0]):
        dt[b] = 0.0
        if blade[b, COL_ACTIVE] > 0:
            edge = edge_of(blade, b)
            i0, i1, j0, j1 = region[b, 0], region[b, 1], region[b, 2], region[b, 3]
            floor = floor_q[b]
            load = ti.i64(0)
            # Nested loops, not an ndrange: an inner ndrange is one flat loop with a division per cell.
            for i in range(i0, i1):
                for j in range(j0, j1):
                    v, u = blade_frame(edge, i, j, dx)
                    if 0 < v <= front_length and ti.abs(u) <= half_width:
                        load += ti.max(h[b, i, j] - ti.max(target[b, i, j], floor), 0)
            share = ti.min(1.0, load * cell_volume / capacity)
            speed = empty_speed - (empty_speed - loaded_speed) * share
            dt[b] = blade[b, COL_ADVANCE] / speed
            elapsed[b] += dt[b]
            f = ti.math.vec3(edge[2], edge[3], 0.0)
            lat = ti.math.vec3(-edge[3], edge[2], 0.0)
            for i in range(i0, i1):
                for j in range(j0, j1):
                    v, u = blade_frame(edge, i, j, dx)
                    if 0 < v <= front_length and load_half_width - dx < ti.abs(u) <= load_half_width:
                        # The load's outer cells shed what stands above the ground past the blade's end.
                        side = ti.math.sign(u)
                        ox = (j + 0.5) * dx - side * dx * edge[3]
                        oy = (i + 0.5) * dx + side * dx * edge[2]
                        oi = ti.math.clamp(ti.cast(ti.floor(oy / dx), ti.i32), 0, h.shape[1] - 1)
                        oj = ti.math.clamp(ti.cast(ti.floor(ox / dx), ti.i32), 0, h.shape[2] - 1)
                        shed = (h[b, i, j] - h[b, oi, oj] - thr_axis) // 2
                        if shed > 0 and (oi != i or oj != j):
                            slot = alloc_slot(state, cursor, b)
                            if slot >= 0:
                                pos = ti.math.vec3((j + 0.5) * dx, (i + 0.5) * dx, h[b, i, j] * q)
                                vel = speed * f + side * spill_speed * lat
                                emit(parts, quanta, state, b, slot, pos, vel, shed)
                                h[b, i, j] -= shed
                                spilled[b] += shed
                                touch(stamp, spans, b, i, j, j, last_sweep)
                    if 0 < v <= FRONT_DEPTH * dx and ti.abs(u) <= half_width + 0.5 * dx:
                        top = ti.max(target[b, i, j], floor) + blade_q
                        extra = h[b, i, j] - top
                        if extra > 0:
                            slot = alloc_slot(state, cursor, b)
                            if slot >= 0:
                                centre = ti.math.vec3((j + 0.5) * dx, (i + 0.5) * dx, top * q)
                                # Over the top, falling behind the blade.
                                pos = centre - (v + 0.5 * dx) * f
                                vel = (speed - spill_speed) * f
                                emit(parts, quanta, state, b, slot, pos, vel, extra)
                                h[b, i, j] = top
                                spilled[b] += extra
                                touch(stamp, spans, b, i, j, j, last_sweep)


@ti.func
def carry_forward_pass(h: ti.template(), wall: ti.template(), blade: ti.template(), dx, half_width, length,
                       thr_axis, thr_diag, cells: ti.template(), hull_x: ti.template(), hull_y: ti.template(),
                       stamp: ti.template(), spans: ti.template(), last_sweep):
    """The blade shoves its load forward: along lines parallel to the heading, one per cell of load width, from
    the blade out to ``length`` ahead, soil moves forward, and only forward, until no step is steeper than the
    repose angle, moving as little as it must.

    With Q(s) the soil in the line's first s + 1 cells and t_s the stable step from cell s to s + 1, a profile
    is stable when R(s) = Q(s) + C(s), C(s) = sum over m <= s of (t_0 + ... + t_(m-1)), is convex; forward-only
    transport means Q <= P, the prefix sums of the line now. The least transport is therefore the greatest
    convex minorant of P + C: its lower convex hull, found in one pass (monotone chain), rounded down to whole
    quanta with both ends exact, so mass is conserved. One pass relaxes a whole line, where local sweeps (or
    pairwise Gauss-Seidel passes) need as many as the line has cells.

    Serial per env: lines cross the same cells when the blade is turned, so a fixed order keeps the result
    deterministic. ``cells``, ``hull_x``, ``hull_y`` are per-env scratch of at least ceil(length / dx) + 1; a
    cell is stored as i << 16 | j (no integer division per cell; sites are under 2**15 cells a side). Each cell
    that changes is a change of sweep ``last_sweep`` for the slippage."""
    nrow, ncol = h.shape[1], h.shape[2]
    ti.loop_config(serialize=runtime.serial)
    for b in range(h.shape[0]):
        if blade[b, COL_ACTIVE] > 0:
            cx, cy, fx, fy = blade[b, COL_CX], blade[b, COL_CY], blade[b, COL_FX], blade[b, COL_FY]
            lines = ti.cast(ti.ceil(2 * half_width / dx), ti.i32)
            steps = ti.cast(ti.ceil(length / dx), ti.i32)
            for k in range(lines):
                u = -half_width + (k + 0.5) * 2 * half_width / lines
                # The line's distinct cells, nearest the blade first.
                n = 0
                for s in range(steps):
                    a = s + 0.5
                    x, y = cx - u * fy + a * dx * fx, cy + u * fx + a * dx * fy
                    i, j = ti.cast(ti.floor(y / dx), ti.i32), ti.cast(ti.floor(x / dx), ti.i32)
                    if 0 <= i < nrow and 0 <= j < ncol and wall[b, i, j] != BLADE:
                        if n == 0 or cells[b, n - 1] != (i << 16 | j):
                            cells[b, n] = i << 16 | j
                            n += 1
                if n >= 2:
                    # Lower convex hull of the points (m, P(m - 1) + C(m - 1)), m = 0..n.
                    top = 0
                    hull_x[b, 0] = 0
                    hull_y[b, 0] = ti.i64(0)
                    prefix = ti.i64(0)
                    c_sum = ti.i64(0)
                    c_step = ti.i64(0)
                    for m in range(1, n + 1):
                        cell = cells[b, m - 1]
                        prefix += h[b, cell >> 16, cell & 0xFFFF]
                        if m >= 2:
                            prev = cells[b, m - 2]
                            axis = (prev >> 16 == cell >> 16) or (prev & 0xFFFF == cell & 0xFFFF)
                            c_step += thr_axis if axis else thr_diag
                        c_sum += c_step
                        y_m = prefix + c_sum
                        # Pop while the last hull point lies on or above the chord to the new point.
                        while top >= 1 and (hull_x[b, top] - hull_x[b, top - 1]) * (y_m - hull_y[b, top - 1]) \
                                <= (hull_y[b, top] - hull_y[b, top - 1]) * (m - hull_x[b, top - 1]):
                            top -= 1
                        top += 1
                        hull_x[b, top] = m
                        hull_y[b, top] = y_m
                    if top < n:  # else the hull holds every point: the line is stable as it stands
                        # Heights from the hull: Q(m - 1) = floor(R(m)) - C(m - 1), R linear on each hull segment
                        # [x0, x1]: floor(y0 + (y1 - y0) (m - x0) / (x1 - x0)) stepped from m - 1 to m as a quotient
                        # and a remainder, one division per segment instead of one per cell (// floors, as in Python).
                        seg = -1
                        x1 = 0
                        r_floor, r_rem, slope, slope_rem, run = ti.i64(0), ti.i64(0), ti.i64(0), ti.i64(0), ti.i64(1)
                        q_prev = ti.i64(0)
                        c_sum = ti.i64(0)
                        c_step = ti.i64(0)
                        for m in range(1, n + 1):
                            cell = cells[b, m - 1]
                            if m >= 2:
                                prev = cells[b, m - 2]
                                axis = (prev >> 16 == cell >> 16) or (prev & 0xFFFF == cell & 0xFFFF)
                                c_step += thr_axis if axis else thr_diag
                            c_sum += c_step
                            if x1 < m:  # the next segment, which starts at m - 1 (hull points are whole m)
                                seg += 1
                                x1 = hull_x[b, seg + 1]
                                run = ti.cast(x1 - hull_x[b, seg], ti.i64)
                                rise = hull_y[b, seg + 1] - hull_y[b, seg]
                                slope = rise // run
                                slope_rem = rise - slope * run
                                r_floor, r_rem = hull_y[b, seg], ti.i64(0)
                            r_floor += slope
                            r_rem += slope_rem
                            if r_rem >= run:
                                r_floor += 1
                                r_rem -= run
                            q = r_floor - c_sum
                            ci, cj, new = cell >> 16, cell & 0xFFFF, ti.cast(q - q_prev, ti.i32)
                            if h[b, ci, cj] != new:
                                h[b, ci, cj] = new
                                touch(stamp, spans, b, ci, cj, cj, last_sweep)
                            q_prev = q


@functools.cache
def build(storage: str) -> SimpleNamespace:
    """This module's kernels for the state arrays of ``storage`` ("ndarray" or "fields", see types.GRIDS)."""
    g = GRIDS[storage]

    @ti.kernel
    def push(h: g.i32, scratch: g.i32, target: g.i32, wall: g.u8, tables: PlanTables, windows: PlanWindows, k: ti.i32,
             blade: Table, win: Windows, prev: Windows, region: Windows, old_region: Windows, wh: ti.i32,
             reals: Reals, ints: Ints, floor_q: PerEnvI, cells: ParticleInts, hull_x: ParticleInts, hull_y: Counts,
             stamp: Stamps, spans: Spans, last_sweep: ti.i32):
        """A sub-step's first half: sub-step k's blade rows and windows taken from the leg's plan (on the device:
        the slippage and ``spill`` read them from ``blade``, ``win`` and ``region``; the last sub-step's window
        and region go to ``prev`` and ``old_region``), the blade region, the edge height, the marks, the cut, and
        the load carried forward. Every height that changes, and every mark and window border that changes at a
        steep cell, is a change of sweep ``last_sweep`` for the slippage (``slippage.touch``, ``border_pass``)."""
        dx, half_width, load_half_width = reals[R_DX], reals[R_HALF_WIDTH], reals[R_LOAD_HALF_WIDTH]
        front_length, max_cut_q = reals[R_LOAD_LENGTH], ints[I_MAX_CUT_Q]
        thr_axis, thr_diag = ints[I_THR_AXIS], ints[I_THR_DIAG]
        ti.loop_config(serialize=runtime.serial)
        for b, c in ti.ndrange(blade.shape[0], BLADE_COLUMNS):
            blade[b, c] = tables[k, b, c]
            if c < 4:
                prev[b, c], win[b, c] = win[b, c], windows[k, b, c]
                old_region[b, c] = region[b, c]
        # A leg's first sub-step sweeps its whole window: its window's move from the last leg's is no change.
        border_pass(h, scratch, win, prev, wh, k > 0, thr_axis, thr_diag, stamp, spans, last_sweep)
        region_pass(blade, win, region, dx, half_width, load_half_width, front_length)
        unmark_pass(h, wall, old_region, region, wh, thr_axis, thr_diag, stamp, spans, last_sweep)
        edge_floor_pass(h, blade, dx, max_cut_q, floor_q)
        cut_pass(h, target, wall, blade, region, wh, dx, half_width, load_half_width, front_length, floor_q, thr_axis,
                 thr_diag, stamp, spans, last_sweep)
        carry_forward_pass(h, wall, blade, dx, load_half_width, front_length, thr_axis, thr_diag, cells, hull_x,
                           hull_y, stamp, spans, last_sweep)

    @ti.kernel
    def spill(h: g.i32, target: g.i32, wall: g.u8, blade: Table, region: Windows, wh: ti.i32, reals: Reals,
              ints: Ints, parts: Particles, quanta: ParticleInts, state: ParticleInts, cursor: PerEnvI,
              floor_q: PerEnvI, dt: PerEnvF, elapsed: PerEnvF, spilled: Totals, moving: PerEnvI, stamp: Stamps,
              spans: Spans, last_sweep: ti.i32):
        """A sub-step's second half, after the slippage sweeps: load, speed and spill; the particles move and
        land. The cells that lose soil to the spill and those the parcels land in are changes of sweep
        ``last_sweep`` for the slippage. The blade's marks stay until the next ``push`` (or ``unmark``)."""
        dx, q, half_width = reals[R_DX], reals[R_QUANTUM], reals[R_HALF_WIDTH]
        load_half_width = reals[R_LOAD_HALF_WIDTH]
        front_length, cell_volume, capacity = reals[R_LOAD_LENGTH], reals[R_CELL_VOLUME], reals[R_CAPACITY]
        empty_speed, loaded_speed, spill_speed = reals[R_EMPTY_SPEED], reals[R_LOADED_SPEED], reals[R_SPILL_SPEED]
        particle_dt, gravity, friction = reals[R_PARTICLE_DT], reals[R_GRAVITY], reals[R_FRICTION]
        blade_q, thr_axis = ints[I_BLADE_Q], ints[I_THR_AXIS]
        ti.loop_config(serialize=runtime.serial)
        for b in range(moving.shape[0]):
            moving[b] = 0
        load_and_spill_pass(h, target, blade, region, dx, q, half_width, load_half_width, blade_q, front_length,
                            floor_q, cell_volume, capacity, empty_speed, loaded_speed, spill_speed, thr_axis, parts,
                            quanta, state, cursor, dt, elapsed, spilled, stamp, spans, last_sweep)
        advance_pass(h, wall, parts, quanta, state, dt, particle_dt, dx, q, gravity, friction)
        deposit_pass(h, parts, quanta, state, dx, 0, moving, stamp, spans, last_sweep)

    @ti.kernel
    def unmark(wall: g.u8, region: Windows, wh: ti.i32, closes: ti.i32):
        """Where the block ``closes`` the leg: the last sub-step's marks cleared (over its blade region, the only
        cells left marked). A flag, not a kernel of its own, so that every block of a size is one launch sequence."""
        fill_pass(wall, region, wh * closes, 0)  # no rows unless it closes: the loop stays a parallel one

    return SimpleNamespace(push=push, spill=spill, unmark=unmark)


_ND = build("ndarray")
push = _ND.push
spill = _ND.spill
