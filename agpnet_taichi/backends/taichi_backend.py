"""The high-fidelity backend: Taichi kernels on integer quanta, with slippage, blade walls and particles."""

from __future__ import annotations

import math
import weakref

import numpy as np
import taichi as ti

from agpnet_taichi.kernels import kernel_set, runtime, slippage

from ..config import SimConfig
from ..legs import LegPlan
from ..piles import Stamp

SETTLE_CHUNK = 32
"""Sweeps between two looks at the per-sweep transfer counts in ``settle``."""
PARTICLE_CHECK_STEPS = 25
"""Particle steps between two looks at how many parcels still move."""
PARTICLE_MAX_TIME = 60.0
"""Simulated seconds after which parcels still moving are deposited where they are."""


def _extent(window: np.ndarray) -> tuple[int, int]:
    """The common loop extent of per-env windows (B, 4)."""
    return int((window[:, 1] - window[:, 0]).max()), int((window[:, 3] - window[:, 2]).max())


class TaichiBackend:
    name = "taichi"

    def __init__(self, config: SimConfig, num_envs: int, arch: str = "auto", cpu_threads: int | None = None,
                 storage: str = "ndarray"):
        self.arch = runtime.init(arch, cpu_threads)
        self.k = kernel_set(storage)
        self.storage = storage
        self.config = config
        b, (nrow, ncol), n = num_envs, config.shape, config.particle_capacity
        self.num_envs = b
        grids = self._grids(storage, (b, nrow, ncol), {"h": ti.i32, "scratch": ti.i32, "target": ti.i32,
                                                       "before": ti.i32, "aux": ti.i32, "rate": ti.f32,
                                                       "share": ti.i32, "wall": ti.u8})
        self.h, self.scratch, self.target, self.before, self.aux = (grids[k] for k in
                                                                    ("h", "scratch", "target", "before", "aux"))
        self.rate, self.share, self.wall = grids["rate"], grids["share"], grids["wall"]
        self.parts = ti.ndarray(ti.f32, (b, n, 6))
        self.quanta = ti.ndarray(ti.i32, (b, n))
        self.state = ti.ndarray(ti.i32, (b, n))
        self.cursor = ti.ndarray(ti.i32, (b,))
        self._per_env_i = {k: ti.ndarray(ti.i32, (b,)) for k in ("floor", "moving")}
        self._per_env_f = {k: ti.ndarray(ti.f32, (b,)) for k in ("dt", "elapsed")}
        self._totals = {k: ti.ndarray(ti.i64, (b,)) for k in ("spilled", "a", "c")}
        self._counts = ti.ndarray(ti.i64, (b, SETTLE_CHUNK))
        line = math.ceil(config.load_length / config.cell_size) + 2  # the load's carry lines (blade.push)
        self._line_cells, self._hull_x = ti.ndarray(ti.i32, (b, line)), ti.ndarray(ti.i32, (b, line))
        self._hull_y = ti.ndarray(ti.i64, (b, line))
        self._slope = ti.ndarray(ti.f32, (b, 1))
        self._stamp = ti.ndarray(ti.i32, (b, -(-nrow // slippage.BAND_ROWS)))
        """The slippage's activity stamps (``kernels.slippage``), numbered by ``_sweep_id``."""
        self._stamp.fill(slippage.ALL_AWAKE)
        self._spans = ti.ndarray(ti.i32, (b, 2, -(-nrow // slippage.BAND_ROWS), 2))
        """Each band's changed columns in a sweep (``kernels.slippage``), written by every sweep."""
        self._sweep_id = 0
        self._plan: tuple[ti.Ndarray, ti.Ndarray] | None = None
        """A leg's plan on the device (``_upload``)."""
        self._blade_now, self._window_now = ti.ndarray(ti.f32, (b, 8)), ti.ndarray(ti.i32, (b, 4))
        self._region_now = ti.ndarray(ti.i32, (b, 4))
        """The sub-step's blade rows, windows and blade regions, written on the device by ``blade.push``."""
        self.full_window = np.tile(np.array([0, nrow, 0, ncol], np.int32), (b, 1))
        for arr in (self.h, self.scratch, self.target, self.before, self.aux, self.rate, self.share, self.parts,
                    self.quanta, self.state, self.cursor):
            arr.fill(0)
        self.wall.from_numpy(np.zeros((b, nrow, ncol), np.uint8))  # fill() would warn of an i32 -> u8 cast
        self.thresholds = config.repose_thresholds()

    def _grids(self, storage: str, shape: tuple[int, int, int], dtypes: dict) -> dict:
        """The (B, H, W) state arrays: ndarrays, or fields in an SNode tree of their own that is freed with
        this backend."""
        if storage == "ndarray":
            return {name: ti.ndarray(dtype, shape) for name, dtype in dtypes.items()}
        builder = ti.FieldsBuilder()
        fields = {name: ti.field(dtype) for name, dtype in dtypes.items()}
        for f in fields.values():
            builder.dense(ti.ijk, shape).place(f)
        weakref.finalize(self, builder.finalize().destroy)
        return fields

    # ---- state -------------------------------------------------------------------------------------------
    def _put(self, dst, q: np.ndarray, envs: np.ndarray) -> None:
        """Grids q (K, H, W) into environments ``envs`` (K,): a whole upload when they are all of them in order,
        else one scatter launch (no read-back of the others)."""
        q = np.ascontiguousarray(q, dtype=np.int32)
        if len(envs) == self.num_envs and np.array_equal(envs, np.arange(self.num_envs)):
            dst.from_numpy(q)
        else:
            self.k.put_envs(dst, q, np.ascontiguousarray(envs, np.int32))

    def set_quanta(self, q: np.ndarray, envs: np.ndarray) -> None:
        self._put(self.h, q, envs)

    def get_quanta(self) -> np.ndarray:
        return self.h.to_numpy()

    def set_target(self, q: np.ndarray, envs: np.ndarray) -> None:
        self._put(self.target, q, envs)

    def get_target(self) -> np.ndarray:
        return self.target.to_numpy()

    def particle_state(self) -> dict:
        return {"particles": self.parts.to_numpy(), "particle_quanta": self.quanta.to_numpy(),
                "particle_state": self.state.to_numpy(), "particle_cursor": self.cursor.to_numpy()}

    def load_particle_state(self, s: dict) -> None:
        self.parts.from_numpy(s["particles"].astype(np.float32))
        self.quanta.from_numpy(s["particle_quanta"].astype(np.int32))
        self.state.from_numpy(s["particle_state"].astype(np.int32))
        self.cursor.from_numpy(s["particle_cursor"].astype(np.int32))

    def add_stamps(self, stamps: list[Stamp], envs: np.ndarray) -> None:
        if not stamps:
            return
        sh = max(s.quanta.shape[0] for s in stamps)
        sw = max(s.quanta.shape[1] for s in stamps)
        block = np.zeros((len(stamps), sh, sw), np.int32)
        place = np.zeros((len(stamps), 5), np.int32)
        for k, (s, b) in enumerate(zip(stamps, envs)):
            block[k, : s.quanta.shape[0], : s.quanta.shape[1]] = s.quanta
            place[k] = (b, s.row, s.col, *s.quanta.shape)
        self.k.add_stamps(self.h, block, place)

    # ---- reductions --------------------------------------------------------------------------------------
    def _total(self, key: str) -> ti.Ndarray:
        arr = self._totals[key]
        arr.fill(0)
        return arr

    def sum_quanta(self) -> np.ndarray:
        out = self._total("a")
        self.k.sum_quanta(self.h, out)
        return out.to_numpy()

    def particle_quanta(self) -> np.ndarray:
        out = self._total("a")
        self.k.carried(self.quanta, out)
        return out.to_numpy()

    def sum_above(self, target_q: np.ndarray | None, offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
        total, cells = self._total("a"), self._total("c")
        target = self.target
        if target_q is not None:
            self.aux.from_numpy(np.ascontiguousarray(target_q, np.int32))
            target = self.aux
        self.k.sum_above(self.h, target, offset, total, cells)
        return total.to_numpy(), cells.to_numpy()

    def max_slope(self) -> np.ndarray:
        self._slope.fill(0)
        self.k.max_slope(self.h, self._slope)
        return self._slope.to_numpy()[:, 0]

    # ---- observation -------------------------------------------------------------------------------------
    def observe(self, poses: np.ndarray, obs_config, envs: np.ndarray) -> np.ndarray:
        """The ego-centric observation (K, 2, m >> N, n >> N) float32 of envs (K,) at their poses (K, 3), via the
        kernel."""
        from ..observation import FRAC_BITS, sampling_frame

        c, s = self.config, obs_config.block
        frame = sampling_frame(poses, obs_config, c.cell_size)
        clip = obs_config.clip_quanta(c.quantum)
        out = np.zeros((len(envs), *obs_config.shape), np.float32)
        self.k.observe(self.h, self.target, np.ascontiguousarray(envs, np.int32), frame, out, s, FRAC_BITS, clip,
                       float(np.float32(clip * s * s)), float(s * s))
        return out

    # ---- slippage ----------------------------------------------------------------------------------------
    def _sweeps(self, n: int, window: np.ndarray, extent: tuple[int, int], counts: ti.Ndarray,
                fresh: bool = True) -> None:
        """n Jacobi sweeps in ``window``, in pairs (one launch each) and a last single sweep; sweep k's
        transfers are counted in counts[:, k % SETTLE_CHUNK]. Only rows with a change nearby in the previous
        sweep are visited (``kernels.slippage``); ``fresh`` (the heights, mask or window changed since the last
        sweep) visits the whole window first."""
        ta, td = self.thresholds
        for k in range(0, n - 1, 2):
            self.k.slip_pair(self.h, self.scratch, self.wall, self.rate, self.share, window, *extent, ta, td,
                             counts, k % SETTLE_CHUNK, self._stamp, self._spans, self._since(fresh and k == 0),
                             self._sweep_id)
            self._sweep_id += 2
        if n % 2:
            since = self._since(fresh and n == 1)
            self.k.slip_rates(self.h, self.wall, window, *extent, ta, td, self.rate, self.share, self._stamp,
                              self._spans, since)
            self.k.slip_apply(self.h, self.scratch, self.wall, self.rate, self.share, window, *extent, ta, td,
                              counts, (n - 1) % SETTLE_CHUNK, self._stamp, self._spans, since, self._sweep_id)
            self._sweep_id += 1
            self.k.copy_window(self.scratch, self.h, window, *extent)

    def _since(self, fresh: bool) -> int:
        """The ``since`` of the next sweep: every row when ``fresh``, else those changed in the last sweep. The
        sweep numbers start again (and the stamps are cleared) long before they could overflow."""
        if self._sweep_id > 2**30:
            self._stamp.fill(slippage.ALL_AWAKE)
            self._sweep_id = 0
            return slippage.ALL_AWAKE
        return slippage.ALL_AWAKE if fresh else self._sweep_id - 1

    def settle(self, max_sweeps: int, window: np.ndarray | None = None) -> int:
        window = self.full_window if window is None else window
        extent = _extent(window)
        done = 0
        while done < max_sweeps:
            chunk = min(SETTLE_CHUNK, max_sweeps - done)
            self._counts.fill(0)
            self._sweeps(chunk, window, extent, self._counts, fresh=done == 0)
            moved = self._counts.to_numpy()[:, :chunk].any(axis=0)
            if not moved.all():
                return done + int(np.argmin(moved))
            done += chunk
        return done

    # ---- particles ---------------------------------------------------------------------------------------
    def spawn(self, parcels: np.ndarray, envs: np.ndarray, quanta: np.ndarray) -> np.ndarray:
        taken = self._total("a")
        self.k.spawn(self.parts, self.quanta, self.state, self.cursor, np.ascontiguousarray(parcels, np.float32),
                     np.ascontiguousarray(envs[None], np.int32), np.ascontiguousarray(quanta[None], np.int32),
                     taken)
        return taken.to_numpy()

    def particles_to_rest(self) -> None:
        """Advance parcels until all have deposited; parcels still moving after PARTICLE_MAX_TIME deposit
        where they are."""
        c = self.config
        dt, moving = self._per_env_f["dt"], self._per_env_i["moving"]
        dt.fill(PARTICLE_CHECK_STEPS * c.particle_dt)
        args = (self.h, self.wall, self.parts, self.quanta, self.state, dt, c.particle_dt, c.cell_size, c.quantum,
                c.gravity, c.friction)
        for _ in range(math.ceil(PARTICLE_MAX_TIME / (PARTICLE_CHECK_STEPS * c.particle_dt))):
            self.k.steps(*args, 0, moving)
            if not moving.to_numpy().any():
                return
        self.k.steps(*args, 1, moving)

    # ---- the blade ---------------------------------------------------------------------------------------
    def _upload(self, plan: LegPlan) -> tuple[ti.Ndarray, ti.Ndarray]:
        """The leg's blade rows and windows on the device, padded to a capacity that only grows: two copies per
        leg, none per sub-step (``blade.push`` takes sub-step k's rows from them)."""
        n = plan.substeps.shape[0]
        if self._plan is None or self._plan[0].shape[0] < n:
            cap = max(n, 2 * self._plan[0].shape[0] if self._plan else 64)
            self._plan = (ti.ndarray(ti.f32, (cap, self.num_envs, 8)), ti.ndarray(ti.i32, (cap, self.num_envs, 4)))
        tables, windows = self._plan
        padded_t = np.zeros(tables.shape, np.float32)
        padded_w = np.zeros(windows.shape, np.int32)
        padded_t[:n], padded_w[:n] = plan.substeps, plan.windows
        tables.from_numpy(padded_t)
        windows.from_numpy(padded_w)
        return tables, windows

    def drive(self, plan: LegPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Run the leg's sub-steps; returns the graded time, the quanta that changed place and the quanta
        spilled per env."""
        c, m = self.config, self.config.machine
        elapsed, spilled, changed = self._per_env_f["elapsed"], self._total("spilled"), self._total("c")
        elapsed.fill(0)
        if plan.substeps.shape[0] == 0:
            return np.zeros(self.num_envs), np.zeros(self.num_envs, np.int64), np.zeros(self.num_envs, np.int64)
        half = m.blade.width / 2
        ta, td = self.thresholds
        floor = self._per_env_i["floor"]
        geometry = (c.cell_size, half, c.load_half_width, c.load_length)
        self.k.copy_window(self.h, self.before, plan.leg_window, *_extent(plan.leg_window))
        tables, windows = self._upload(plan)
        blade, win, region = self._blade_now, self._window_now, self._region_now
        for k in range(plan.substeps.shape[0]):
            self.k.push(self.h, self.target, self.wall, tables, windows, k, blade, win, region, plan.extent[0],
                        *geometry, c.quanta(m.max_cut_depth), ta, td, floor, self._line_cells, self._hull_x,
                        self._hull_y)
            self._sweeps(c.slip_sweeps_per_substep, win, plan.extent, self._counts)
            self.k.spill(self.h, self.target, self.wall, blade, region, plan.extent[0], c.cell_size, c.quantum, half,
                          c.load_half_width, c.load_length, c.quanta(m.blade.height), ta, c.quantum_volume,
                          m.blade.j1265_capacity, m.forward_speed, m.loaded_speed, c.spill_speed, c.particle_dt,
                          c.gravity, c.friction, self.parts, self.quanta, self.state, self.cursor, floor,
                          self._per_env_f["dt"], elapsed, spilled, self._per_env_i["moving"])
        self.particles_to_rest()
        self.settle(c.settle_sweeps_after_leg, plan.leg_window)
        self.k.abs_change(self.h, self.before, plan.leg_window, *_extent(plan.leg_window), changed)
        return elapsed.to_numpy().astype(np.float64), changed.to_numpy() // 2, spilled.to_numpy()
