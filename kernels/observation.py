"""The observation kernel: the ego-centric view of dH = H - H_des, rotated into each dozer's frame and
down-sampled by 2^N, for B environments in one launch.

The geometry is defined once, in ``agpnet_taichi.sim.observation`` (see its docstring); this kernel only walks the
per-env sampling frame that ``sampling_frame`` computes there: int64 fixed point (``frac`` fractional bits) of
the centre of view sample (0, 0) and of the steps of one row down and one column right, in site cells. Sample
(a, b) reads cell (floor(y), floor(x)) of O + a D + b E, or is outside the site. One thread per output pixel
sums its 2^N x 2^N samples in a fixed order in 64-bit integers (no atomics), so the result does not depend on
threads, and equals the numpy reference ``observe_numpy`` but for the last division to float32.
"""

import functools
from types import SimpleNamespace

import taichi as ti

from . import runtime
from .types import GRIDS, PerEnvI

Frames = ti.types.ndarray(dtype=ti.i64, ndim=2)
"""(B, 6) int64 sampling frames (Ox, Oy, Dx, Dy, Ex, Ey), fixed point."""
Observations = ti.types.ndarray(dtype=ti.f32, ndim=4)
"""(B, 2, m >> N, n >> N) float32: channel 0 the mean clipped dH / dh_range, channel 1 the outside fraction."""


@functools.cache
def build(storage: str) -> SimpleNamespace:
    """This module's kernels for the state arrays of ``storage`` ("ndarray" or "fields", see types.GRIDS)."""
    g = GRIDS[storage]

    @ti.kernel
    def observe(h: g.i32, target: g.i32, envs: PerEnvI, frame: Frames, out: Observations, block: ti.i32,
                frac: ti.i32, clip: ti.i64, dh_scale: ti.f32, out_scale: ti.f32):
        """out[k] of env envs[k] for every k: ``block`` = 2^N samples per pixel side, ``clip`` the clip range of dH in
        quanta; channel 0 = sum(clipped dH) / dh_scale (dh_scale = clip * block^2), channel 1 = outside
        samples / out_scale (out_scale = block^2)."""
        nrow, ncol = h.shape[1], h.shape[2]
        ti.loop_config(serialize=runtime.serial)
        for k, pr, pc in ti.ndrange(out.shape[0], out.shape[2], out.shape[3]):
            b = envs[k]
            ox, oy = frame[k, 0], frame[k, 1]
            drx, dry = frame[k, 2], frame[k, 3]
            dcx, dcy = frame[k, 4], frame[k, 5]
            total = ti.i64(0)
            outside = 0
            for u in range(block):
                a = ti.i64(pr * block + u)
                rx = ox + a * drx
                ry = oy + a * dry
                for v in range(block):
                    c = ti.i64(pc * block + v)
                    j = (rx + c * dcx) >> frac
                    i = (ry + c * dcy) >> frac
                    if 0 <= i < nrow and 0 <= j < ncol:
                        ci, cj = ti.i32(i), ti.i32(j)
                        dq = ti.i64(h[b, ci, cj]) - ti.i64(target[b, ci, cj])
                        total += ti.min(ti.max(dq, -clip), clip)
                    else:
                        outside += 1
            out[k, 0, pr, pc] = ti.f32(total) / dh_scale
            out[k, 1, pr, pc] = ti.f32(outside) / out_scale

    return SimpleNamespace(observe=observe)


_ND = build("ndarray")
observe = _ND.observe
