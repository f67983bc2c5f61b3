"""Array types shared by the kernels. Heights are int32 quanta laid out (B, H, W): env, row (y), column (x)."""

from types import SimpleNamespace

import taichi as ti

Heights = ti.types.ndarray(dtype=ti.i32, ndim=3)
"""An int32 (B, H, W) array passed per call (a numpy array)."""
GRIDS = {
    "ndarray": SimpleNamespace(i32=Heights, u8=ti.types.ndarray(dtype=ti.u8, ndim=3),
                               f32=ti.types.ndarray(dtype=ti.f32, ndim=3)),
    "fields": SimpleNamespace(i32=ti.template(), u8=ti.template(), f32=ti.template()),
}
"""Annotations of the simulator's (B, H, W) state arrays per storage. ndarrays are generic: one compiled kernel
serves every simulator. Fields give shapes known at compile time, so LLVM vectorizes the slippage's interior
loop, but every simulator's fields compile the kernels anew (template arguments)."""
Windows = ti.types.ndarray(dtype=ti.i32, ndim=2)
"""(B, 4) per-env cell windows [i0, i1, j0, j1), half-open; kernels loop over a common (wh, ww) extent."""
Counts = ti.types.ndarray(dtype=ti.i64, ndim=2)
Stamps = ti.types.ndarray(dtype=ti.i32, ndim=2)
"""(B, rows / BAND_ROWS) the number of the last sweep that changed each activity band of rows (``slippage``)."""
Spans = ti.types.ndarray(dtype=ti.i32, ndim=4)
"""(B, 2, rows / BAND_ROWS, 2) each band's first and last changed column in a sweep, in the slot of the sweep
number's parity (``slippage``)."""
Totals = ti.types.ndarray(dtype=ti.i64, ndim=1)
PerEnvF = ti.types.ndarray(dtype=ti.f32, ndim=1)
PerEnvI = ti.types.ndarray(dtype=ti.i32, ndim=1)
Table = ti.types.ndarray(dtype=ti.f32, ndim=2)
"""(B, 8) the blade table of the sub-step running, one row per env, its columns named below."""
PlanTables = ti.types.ndarray(dtype=ti.f32, ndim=3)
"""(n, B, 8) a leg's blade table rows, sub-step by sub-step (``substeps.LegPlan.substeps``), uploaded once per leg."""
PlanWindows = ti.types.ndarray(dtype=ti.i32, ndim=3)
"""(n, B, 4) a leg's per-sub-step windows (``substeps.LegPlan.windows``), uploaded once per leg."""
Particles = ti.types.ndarray(dtype=ti.f32, ndim=3)
"""(B, N, 6) particle position (x, y, z) and velocity (vx, vy, vz), SI units."""
ParticleInts = ti.types.ndarray(dtype=ti.i32, ndim=2)
"""(B, N) per-particle integers: quanta carried, or state."""

Reals = ti.types.ndarray(dtype=ti.f32, ndim=1)
"""The soil's and the machine's real constants that the blade and particle kernels read, at the offsets below
(``TaichiBackend`` fills them once): named, where 13 positional scalars were."""
(R_DX, R_QUANTUM, R_HALF_WIDTH, R_LOAD_HALF_WIDTH, R_LOAD_LENGTH, R_CELL_VOLUME, R_CAPACITY, R_EMPTY_SPEED,
 R_LOADED_SPEED, R_SPILL_SPEED, R_PARTICLE_DT, R_GRAVITY, R_FRICTION) = range(13)
"""Cell size (m), height quantum (m), blade half width (m), load half width (m), load length (m), a quantum's
volume (m^3), the blade's J1265 capacity (m^3), empty and loaded forward speed (m/s), the spill's sideways speed
(m/s), the particle time step (s), gravity (m/s^2), the parcels' friction coefficient."""
REALS = 13
Ints = ti.types.ndarray(dtype=ti.i32, ndim=1)
"""The integer constants, at the offsets below."""
I_THR_AXIS, I_THR_DIAG, I_MAX_CUT_Q, I_BLADE_Q = range(4)
"""The stable height difference along an axis and a diagonal, the machine's cut depth and the blade's height, in
quanta."""
INTS = 4

# Columns of the blade table (``Table``; a leg's rows are ``substeps.LegPlan.substeps``).
COL_CX, COL_CY = 0, 1
"""The blade's centre (m)."""
COL_FX, COL_FY = 2, 3
"""The heading, a unit vector."""
COL_ADVANCE = 4
"""How far the blade moves in this sub-step (m)."""
COL_REF_X, COL_REF_Y = 5, 6
"""The machine's reference point (m), where the edge height is read."""
COL_ACTIVE = 7
"""1 where the env's blade works in this sub-step, 0 where its leg is over (or does not grade)."""
BLADE_COLUMNS = 8

# Particle states.
FREE = 0
MOVING = 1
RESTING = 2

# Mask values of the blade's footprint.
BLADE = 1
"""The blade's cells: no slippage, no resting particles, no carrying."""
LOAD = 2
"""The load's cells ahead of the blade, within its width: it moves with the blade (``blade.carry_forward``),
slips within itself but not across its border, and loses soil past the blade's ends as particles."""
