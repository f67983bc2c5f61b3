"""Spillage particles: parcels of whole quanta with a position and a velocity.

A parcel flies under gravity, then slides on the height field, pushed down the local slope and slowed by
Coulomb friction; once it stops on ground that can hold it (slope under the friction coefficient) and outside
the blade, it deposits its quanta into the cell below. Motion reads the height field only; deposits are a
second kernel of integer atomics, so the result is independent of thread order and mass is exact.
Slots are allocated by a serial scan per environment, so which parcel takes which slot is deterministic too.
"""

import functools
from types import SimpleNamespace

import taichi as ti

from . import runtime
from .slippage import touch
from .types import (BLADE, FREE, GRIDS, MOVING, R_DX, R_FRICTION, R_GRAVITY, R_PARTICLE_DT, R_QUANTUM, RESTING,
                    ParticleInts, Particles, PerEnvF, PerEnvI, Reals, Spans, Stamps, Table, Totals)


@ti.func
def alloc_slot(state: ti.template(), cursor: ti.template(), b: ti.i32) -> ti.i32:
    """The first free slot of env b at or after its cursor (circularly), or -1 when all are taken."""
    n = state.shape[1]
    found = -1
    start = cursor[b]
    for k in range(n):  # a serial loop: it stops at the first free slot
        slot = start + k - ti.select(start + k >= n, n, 0)
        if state[b, slot] == FREE:
            found = slot
            break
    if found >= 0:
        cursor[b] = (found + 1) % n
    return found


@ti.func
def emit(parts: ti.template(), quanta: ti.template(), state: ti.template(), b: ti.i32, slot: ti.i32,
         pos: ti.math.vec3, vel: ti.math.vec3, amount: ti.i32):
    for c in ti.static(range(3)):
        parts[b, slot, c] = pos[c]
        parts[b, slot, 3 + c] = vel[c]
    quanta[b, slot] = amount
    state[b, slot] = MOVING


@ti.func
def _cell(x, y, dx, nrow, ncol):
    return ti.math.clamp(ti.cast(ti.floor(y / dx), ti.i32), 0, nrow - 1), \
        ti.math.clamp(ti.cast(ti.floor(x / dx), ti.i32), 0, ncol - 1)


SLOT_BLOCK = 64
"""Slots one thread of the particle passes visits in order: most slots are free, and a flat loop over every slot
spends more on splitting its index than on a free slot."""


@ti.func
def _slots(state: ti.template(), c):
    """Block c's slots [k0, k1)."""
    k0 = c * SLOT_BLOCK
    return k0, ti.min(k0 + SLOT_BLOCK, state.shape[1])


@ti.func
def _advance(h: ti.template(), wall: ti.template(), parts: ti.template(), state: ti.template(), dt: ti.template(),
             dt_max, dx, q, g, mu, nrow, ncol, xmax, ymax, b, k):
    """``advance_pass`` for slot k of env b."""
    if state[b, k] == MOVING and dt[b] > 0:
        n = ti.cast(ti.ceil(dt[b] / dt_max), ti.i32)
        step = dt[b] / n
        p = ti.math.vec3(parts[b, k, 0], parts[b, k, 1], parts[b, k, 2])
        v = ti.math.vec3(parts[b, k, 3], parts[b, k, 4], parts[b, k, 5])
        resting = False
        for _ in range(n):
            if not resting:
                i, j = _cell(p.x, p.y, dx, nrow, ncol)
                ground = h[b, i, j] * q
                if p.z > ground + 1e-6:  # flying
                    v.z -= g * step
                    p += v * step
                else:  # sliding: down the slope, against friction
                    gx = (h[b, i, ti.min(j + 1, ncol - 1)] - h[b, i, ti.max(j - 1, 0)]) * q / (2 * dx)
                    gy = (h[b, ti.min(i + 1, nrow - 1), j] - h[b, ti.max(i - 1, 0), j]) * q / (2 * dx)
                    # On a slope of gradient G the pull is g G / (1 + |G|^2) and the friction mu g / (1 + |G|^2)
                    # (an inclined plane's sin cos and cos^2), so a cliff between two cells never flings a parcel.
                    cos2 = 1.0 / (1.0 + gx * gx + gy * gy)
                    vh = ti.math.vec2(v.x - g * gx * cos2 * step, v.y - g * gy * cos2 * step)
                    speed = vh.norm()
                    brake = mu * g * cos2 * step
                    vh = vh * (speed - brake) / speed if speed > brake else ti.math.vec2(0.0, 0.0)
                    v = ti.math.vec3(vh.x, vh.y, 0.0)
                    p.x += v.x * step
                    p.y += v.y * step
                    if speed <= brake and gx * gx + gy * gy <= mu * mu and wall[b, i, j] != BLADE:
                        resting = True
                # The site's border stops a parcel.
                if p.x < 0 or p.x > xmax:
                    p.x = ti.math.clamp(p.x, 0.0, xmax)
                    v.x = 0.0
                if p.y < 0 or p.y > ymax:
                    p.y = ti.math.clamp(p.y, 0.0, ymax)
                    v.y = 0.0
                i2, j2 = _cell(p.x, p.y, dx, nrow, ncol)
                ground2 = h[b, i2, j2] * q
                if p.z <= ground2:
                    p.z = ground2
                    v.z = 0.0
        for c in ti.static(range(3)):
            parts[b, k, c] = p[c]
            parts[b, k, 3 + c] = v[c]
        if resting:
            state[b, k] = RESTING


@ti.func
def advance_pass(h: ti.template(), wall: ti.template(), parts: ti.template(), quanta: ti.template(),
                 state: ti.template(), dt: ti.template(), dt_max, dx, q, g, mu):
    """Move every parcel of env b by dt[b] seconds (in steps of at most dt_max); mark those at rest RESTING."""
    nrow, ncol = h.shape[1], h.shape[2]
    xmax, ymax = ncol * dx * (1 - 1e-6), nrow * dx * (1 - 1e-6)
    ti.loop_config(serialize=runtime.serial)
    for b, c in ti.ndrange(parts.shape[0], -(-parts.shape[1] // SLOT_BLOCK)):
        k0, k1 = _slots(state, c)
        for k in range(k0, k1):
            _advance(h, wall, parts, state, dt, dt_max, dx, q, g, mu, nrow, ncol, xmax, ymax, b, k)


@ti.func
def deposit_pass(h: ti.template(), parts: ti.template(), quanta: ti.template(), state: ti.template(), dx,
                 everything, moving: ti.template(), stamp: ti.template(), spans: ti.template(), last_sweep):
    """Deposit RESTING parcels (all parcels if ``everything``) into the cell below, each a change of sweep
    ``last_sweep`` for the slippage (``slippage.touch``); count those still moving."""
    nrow, ncol = h.shape[1], h.shape[2]
    ti.loop_config(serialize=runtime.serial)
    for b, c in ti.ndrange(parts.shape[0], -(-parts.shape[1] // SLOT_BLOCK)):
        k0, k1 = _slots(state, c)
        still = 0
        for k in range(k0, k1):
            s = state[b, k]
            if s == RESTING or (s == MOVING and everything != 0):
                i, j = _cell(parts[b, k, 0], parts[b, k, 1], dx, nrow, ncol)
                ti.atomic_add(h[b, i, j], quanta[b, k])
                touch(stamp, spans, b, i, j, j, last_sweep)
                quanta[b, k] = 0
                state[b, k] = FREE
            elif s == MOVING:
                still += 1
        if still > 0:
            ti.atomic_add(moving[b], still)


@functools.cache
def build(storage: str) -> SimpleNamespace:
    """This module's kernels for the state arrays of ``storage`` ("ndarray" or "fields", see types.GRIDS)."""
    g = GRIDS[storage]

    @ti.kernel
    def steps(h: g.i32, wall: g.u8, parts: Particles, quanta: ParticleInts, state: ParticleInts, dt: PerEnvF,
              reals: Reals, everything: ti.i32, moving: PerEnvI, stamp: Stamps, spans: Spans, last_sweep: ti.i32):
        """Advance every parcel by dt[b], deposit those at rest (all of them if ``everything``) and count in
        ``moving`` (zeroed here) those still moving; the time step, cell size, quantum, gravity and friction from
        ``reals`` (``types.Reals``)."""
        dt_max, dx, q = reals[R_PARTICLE_DT], reals[R_DX], reals[R_QUANTUM]
        gravity, friction = reals[R_GRAVITY], reals[R_FRICTION]
        ti.loop_config(serialize=runtime.serial)
        for b in range(moving.shape[0]):
            moving[b] = 0
        advance_pass(h, wall, parts, quanta, state, dt, dt_max, dx, q, gravity, friction)
        deposit_pass(h, parts, quanta, state, dx, everything, moving, stamp, spans, last_sweep)

    return SimpleNamespace(steps=steps)


steps = build("ndarray").steps


@ti.kernel
def carried(quanta: ParticleInts, out: Totals):
    ti.loop_config(serialize=runtime.serial)
    for b, k in ti.ndrange(quanta.shape[0], quanta.shape[1]):
        ti.atomic_add(out[b], ti.cast(quanta[b, k], ti.i64))


@ti.kernel
def spawn(parts: Particles, quanta: ParticleInts, state: ParticleInts, cursor: PerEnvI,
          new: Table, new_env: ParticleInts, new_quanta: ParticleInts, taken: Totals):
    """Add parcels ``new[k] = (x, y, z, vx, vy, vz)`` carrying ``new_quanta[0, k]`` quanta to env
    ``new_env[0, k]``; ``taken[b]`` receives the quanta that found a slot (a full env refuses the rest)."""
    ti.loop_config(serialize=runtime.serial)
    for b in range(parts.shape[0]):
        for k in range(new.shape[0]):
            if new_env[0, k] == b:
                slot = alloc_slot(state, cursor, b)
                if slot >= 0:
                    emit(parts, quanta, state, b, slot,
                         ti.math.vec3(new[k, 0], new[k, 1], new[k, 2]),
                         ti.math.vec3(new[k, 3], new[k, 4], new[k, 5]), new_quanta[0, k])
                    taken[b] += new_quanta[0, k]
