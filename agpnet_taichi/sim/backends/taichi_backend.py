"""The high-fidelity backend: Taichi kernels on integer quanta, with slippage, blade walls and particles."""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable

import numpy as np
import taichi as ti

from agpnet_taichi.kernels import kernel_set, runtime, slippage, types

from ..config import SimConfig
from ..observation import FRAC_BITS, sampling_frame
from ..piles import Stamp
from ..substeps import LegPlan

SETTLE_CHUNK = 32
"""Sweeps between two looks at the per-sweep transfer counts in ``settle``."""
PARTICLE_CHECK_STEPS = 25
"""Particle steps between two looks at how many parcels still move."""
PARTICLE_LAUNCHES_PER_LOOK = (4, 32)
"""Launches of PARTICLE_CHECK_STEPS particle steps (one compute graph on ndarrays) between two looks: the first
look after 4, each later one after twice as many as the last, at most 32. A spill's parcels land within the
first; a dumped load's fly longer and take a few looks, not one per 4 launches."""
SUBSTEP_BLOCK = 32
"""The most sub-steps of a leg one launch sequence runs (one compute graph on ndarrays): K sub-steps take
``power_blocks(K)`` (37 = 32 + 4 + 1), so a leg costs a few host calls, not one per sub-step."""
SUBSTEP_OPENS_ON_CHANGES = True
"""A leg's sub-step after the first opens with a sweep of only the cells that may change: those near the last
sweep's changes and near what the blade and the parcels changed since (``kernels.slippage.touch``): heights, and
the marks and the window's border where they open or close a pair out of repose (``kernels.slippage.steep``,
``border_pass``); False sweeps its whole window (the same result, for the tests to compare)."""
PARTICLE_MAX_TIME = 60.0
"""Simulated seconds after which parcels still moving are deposited where they are."""


_PARTICLE_ARGS = ("h", "wall", "parts", "quanta", "state", "dt", "reals", "everything", "moving", "stamp", "spans",
                  "mark")
"""The arguments of a particle step (``kernels.particles.steps``), by name."""
_SEQUENCES: dict[tuple, runtime.Launches] = {}
"""The launch sequences (``TaichiBackend._launches``) by storage, kind and size, shared by every backend of the
process: a sequence names its arguments and binds no backend's arrays (nor their shapes), and Taichi runs once
per process (``kernels.runtime.init``), so a second backend compiles no graph again."""


def power_blocks(count: int, largest: int = SUBSTEP_BLOCK) -> list[int]:
    """The block sizes that run ``count`` steps in order: blocks of ``largest`` (a power of two), then the rest in
    powers of two, so that a few launch sequences (one per power) serve every count: 37 -> [32, 4, 1]."""
    full, rest = divmod(count, largest)
    return [largest] * full + [1 << bit for bit in reversed(range(rest.bit_length())) if rest >> bit & 1]


def _powers(largest: int) -> list[int]:
    """Every block size ``power_blocks`` gives with blocks of at most ``largest``: 1, 2, 4, ..., largest."""
    return [1 << p for p in range(largest.bit_length())]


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
        self._window_last, self._region_now = ti.ndarray(ti.i32, (b, 4)), ti.ndarray(ti.i32, (b, 4))
        self._region_last = ti.ndarray(ti.i32, (b, 4))
        """The sub-step's blade rows, windows and blade regions (and the last sub-step's), written on the device
        by ``blade.push``."""
        self.full_window = np.tile(np.array([0, nrow, 0, ncol], np.int32), (b, 1))
        for arr in (self.h, self.scratch, self.target, self.before, self.aux, self.rate, self.share, self.parts,
                    self.quanta, self.state, self.cursor, self._region_now):
            arr.fill(0)
        self.wall.from_numpy(np.zeros((b, nrow, ncol), np.uint8))  # fill() would warn of an i32 -> u8 cast
        self.thresholds = config.repose_thresholds()
        self._settle_window = ti.ndarray(ti.i32, (b, 4))
        self._args = self._named_args()
        self._compile_sequences()

    def _constants(self) -> tuple[ti.Ndarray, ti.Ndarray]:
        """The blade's and the particles' constants on the device, packed at the offsets ``kernels.types`` names:
        (reals, ints)."""
        c, m = self.config, self.config.machine
        ta, td = self.thresholds
        reals = np.zeros(types.REALS, np.float32)
        for offset, value in ((types.R_DX, c.cell_size), (types.R_QUANTUM, c.quantum),
                              (types.R_HALF_WIDTH, m.blade.width / 2), (types.R_LOAD_HALF_WIDTH, c.load_half_width),
                              (types.R_LOAD_LENGTH, c.load_length), (types.R_CELL_VOLUME, c.quantum_volume),
                              (types.R_CAPACITY, m.blade.j1265_capacity), (types.R_EMPTY_SPEED, m.forward_speed),
                              (types.R_LOADED_SPEED, m.loaded_speed), (types.R_SPILL_SPEED, c.spill_speed),
                              (types.R_PARTICLE_DT, c.particle_dt), (types.R_GRAVITY, c.gravity),
                              (types.R_FRICTION, c.friction)):
            reals[offset] = value
        ints = np.zeros(types.INTS, np.int32)
        for offset, value in ((types.I_THR_AXIS, ta), (types.I_THR_DIAG, td), (types.I_MAX_CUT_Q,
                              c.quanta(m.max_cut_depth)), (types.I_BLADE_Q, c.quanta(m.blade.height))):
            ints[offset] = value
        on_device = ti.ndarray(ti.f32, reals.shape), ti.ndarray(ti.i32, ints.shape)
        on_device[0].from_numpy(reals)
        on_device[1].from_numpy(ints)
        return on_device

    def _named_args(self) -> dict:
        """The arguments the launch sequences share, by name: the state arrays and the constants."""
        reals, ints = self._constants()
        ta, td = self.thresholds
        return {
            "h": self.h, "scratch": self.scratch, "target": self.target, "wall": self.wall, "rate": self.rate,
            "share": self.share, "counts": self._counts, "stamp": self._stamp, "spans": self._spans,
            "blade": self._blade_now, "region": self._region_now, "old_region": self._region_last,
            "floor": self._per_env_i["floor"], "line_cells": self._line_cells, "hull_x": self._hull_x,
            "hull_y": self._hull_y, "parts": self.parts, "quanta": self.quanta, "state": self.state,
            "cursor": self.cursor, "dt": self._per_env_f["dt"], "elapsed": self._per_env_f["elapsed"],
            "spilled": self._totals["spilled"], "moving": self._per_env_i["moving"], "reals": reals,
            "ints": ints, "thr_axis": int(ta), "thr_diag": int(td)}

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
        c, s = self.config, obs_config.block
        frame = sampling_frame(poses, obs_config, c.cell_size)
        clip = obs_config.clip_quanta(c.quantum)
        out = np.zeros((len(envs), *obs_config.shape), np.float32)
        self.k.observe(self.h, self.target, np.ascontiguousarray(envs, np.int32), frame, out, s, FRAC_BITS, clip,
                       float(np.float32(clip * s * s)), float(s * s))
        return out

    # ---- slippage ----------------------------------------------------------------------------------------
    def _launches(self, key: tuple, steps: Callable[[], list]) -> runtime.Launches:
        """The launch sequence ``key`` of this storage, built by ``steps`` on its first use in the process: a
        compute graph on ndarrays, compiled once for every backend (``_SEQUENCES``)."""
        key = (self.storage, *key)
        if key not in _SEQUENCES:
            _SEQUENCES[key] = runtime.Launches(steps(), graph=self.storage == "ndarray")
        return _SEQUENCES[key]

    def _sweeps(self, n: int, start: bool = False) -> runtime.Launches:
        """A settle's chunk: the transfer counts cleared, then n sweeps in the window "window" (``_sweep_steps``);
        with ``start``, after a settle's start (copy the window's heights to the other buffer, mark its steep cells:
        ``kernels.slippage.start_pass``)."""
        begin = [(self.k.clear_counts, ("counts",))]
        if start:
            begin.append((self.k.settle_start, ("h", "scratch", "window", "wh", "ww", "thr_axis", "thr_diag",
                                                "stamp", "spans", "mark")))
        return self._launches(("settle" if start else "sweeps", n), lambda: begin + self._sweep_steps(n))

    def _particles(self, n: int) -> runtime.Launches:
        """n launches of PARTICLE_CHECK_STEPS particle steps."""
        return self._launches(("particles", n), lambda: [(self.k.steps, _PARTICLE_ARGS)] * n)

    def _substeps(self, n: int) -> runtime.Launches:
        """A block of n sub-steps of a leg (``_substep_steps``)."""
        sweeps = self.config.slip_sweeps_per_substep
        return self._launches(("substeps", sweeps, n), lambda: self._substep_steps(sweeps, n))

    def _compile_sequences(self) -> None:
        """Compile every launch sequence a step uses (each block size of ``power_blocks``, the settle's chunk) now,
        once per process, so that no step stalls for a second or so when a leg first needs a new block."""
        for n in _powers(SUBSTEP_BLOCK):
            self._substeps(n).compile()
        for n in _powers(PARTICLE_LAUNCHES_PER_LOOK[1]):
            self._particles(n).compile()
        for start in (True, False):
            self._sweeps(SETTLE_CHUNK, start).compile()

    def _sweep_steps(self, n: int, suffix: str = "") -> list:
        """n Jacobi sweeps in the window named "window": in pairs (one kernel each) and a last single sweep, their
        numbers named with ``suffix`` (``_sweep_values``)."""
        grids = ("h", "scratch", "wall", "rate", "share", "window", "wh", "ww", "thr_axis", "thr_diag", "counts")
        steps = [(self.k.slip_pair, (*grids, f"slot{p}", "stamp", "spans", f"since{p}{suffix}", f"sweep{p}{suffix}"))
                 for p in range(n // 2)]
        if n % 2:
            since = f"since_last{suffix}"
            steps += [(self.k.slip_rates, ("h", "wall", "window", "wh", "ww", "thr_axis", "thr_diag", "rate", "share",
                                           "stamp", "spans", since, f"sweep_last{suffix}")),
                      (self.k.slip_apply, (*grids, "slot_last", "stamp", "spans", since, f"sweep_last{suffix}")),
                      (self.k.copy_window, ("scratch", "h", "window", "wh", "ww"))]
        return steps

    def _reserve(self, sweeps: int) -> None:
        """Start the sweep numbers again (and clear the stamps) when the next ``sweeps`` would pass 2**30: long
        before they could overflow, and only before a sequence that starts fresh (a settle or a leg), since a
        sweep that is not fresh reads the stamps of the one before it."""
        if self._sweep_id + sweeps > 2**30:
            self._stamp.fill(slippage.ALL_AWAKE)
            self._sweep_id = 0

    def _sweep_values(self, n: int, fresh: bool, suffix: str = "") -> dict:
        """The numbers of the next n sweeps (``_sweep_steps``'s arguments, named with ``suffix``): sweep k's
        transfers are counted in counts[:, k % SETTLE_CHUNK]. Numbers only grow, and a sweep visits only the
        cells near the changes of the sweep numbered one less (``kernels.slippage``); ``fresh`` (the heights, mask
        or window changed in ways no stamp records) visits the whole window first."""
        s = self._sweep_id
        values = {}
        for p in range(n // 2):
            values.update({f"slot{p}": 2 * p % SETTLE_CHUNK, f"sweep{p}{suffix}": s + 2 * p,
                           f"since{p}{suffix}": self._since(fresh and p == 0, s + 2 * p)})
        if n % 2:
            values.update({"slot_last": (n - 1) % SETTLE_CHUNK,
                           f"since_last{suffix}": self._since(fresh and n == 1, s + n - 1),
                           f"sweep_last{suffix}": s + n - 1})
        self._sweep_id += n
        return values

    @staticmethod
    def _since(fresh: bool, sweep: int) -> int:
        """The ``since`` of sweep number ``sweep``: every row when ``fresh``, else those the sweep before changed."""
        return slippage.ALL_AWAKE if fresh else sweep - 1

    def settle(self, max_sweeps: int, window: np.ndarray | None = None) -> int:
        window = self.full_window if window is None else window
        wh, ww = _extent(window)
        self._settle_window.from_numpy(np.ascontiguousarray(window, np.int32))
        done = 0
        self._reserve(max_sweeps)
        while done < max_sweeps:
            chunk = min(SETTLE_CHUNK, max_sweeps - done)
            # The first sweep visits the steep cells' neighbourhoods, not the whole window (start_pass).
            mark = self._sweep_id - 1
            self._sweeps(chunk, start=done == 0).run({**self._args, "window": self._settle_window, "wh": wh,
                                                      "ww": ww, "mark": mark,
                                                      **self._sweep_values(chunk, fresh=False)})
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
        """Advance parcels until all have deposited, looking after PARTICLE_LAUNCHES_PER_LOOK launches (one
        that finds no parcel moving changes nothing, so the looks' spacing does not change the result); parcels
        still moving after PARTICLE_MAX_TIME deposit where they are."""
        c = self.config
        self._per_env_f["dt"].fill(PARTICLE_CHECK_STEPS * c.particle_dt)
        budget, done = math.ceil(PARTICLE_MAX_TIME / (PARTICLE_CHECK_STEPS * c.particle_dt)), 0
        per_look, most = PARTICLE_LAUNCHES_PER_LOOK
        values = {**self._args, "everything": 0, "mark": self._sweep_id - 1}
        while done < budget:
            m = min(per_look, budget - done)
            per_look = min(2 * per_look, most)
            for size in power_blocks(m, most):  # the budget's remainder too: no sequence of an odd size
                self._particles(size).run(values)
            done += m
            if not self._per_env_i["moving"].to_numpy().any():
                return
        self._particles(1).run({**values, "everything": 1})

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
        """Run the leg's sub-steps, each one launch sequence (``_substep_steps``); returns the graded time, the
        quanta that changed place and the quanta spilled per env."""
        c = self.config
        if plan.substeps.shape[0] == 0:
            return np.zeros(self.num_envs), np.zeros(self.num_envs, np.int64), np.zeros(self.num_envs, np.int64)
        elapsed, spilled, changed = self._per_env_f["elapsed"], self._total("spilled"), self._total("c")
        elapsed.fill(0)
        self.k.copy_window(self.h, self.before, plan.leg_window, *_extent(plan.leg_window))
        tables, windows = self._upload(plan)
        n, count = c.slip_sweeps_per_substep, plan.substeps.shape[0]
        self._reserve(n * count)
        leg = {**self._args, "tables": tables, "windows": windows, "window": self._window_now,
               "prev": self._window_last, "wh": plan.extent[0], "ww": plan.extent[1]}
        first = 0
        for size in power_blocks(count):
            block = self._substeps(size)
            values = {**leg, "closes": int(first + size == count)}
            for j in range(size):
                # Sub-step k's first sweep visits the cells near the last sweep's changes and near those the
                # blade, the window's move and the parcels made since, recorded as changes of that sweep ("mark");
                # the leg's first sub-step sweeps its whole window.
                values[f"mark{j}"] = self._sweep_id - 1
                values.update(self._sweep_values(n, fresh=first + j == 0 or not SUBSTEP_OPENS_ON_CHANGES,
                                                 suffix=f"@{j}"))
                values[f"k{j}"] = first + j
            values[f"mark{size}"] = self._sweep_id - 1
            block.run(values)
            first += size
        self.particles_to_rest()
        self.settle(c.settle_sweeps_after_leg, plan.leg_window)
        self.k.abs_change(self.h, self.before, plan.leg_window, *_extent(plan.leg_window), changed)
        return elapsed.to_numpy().astype(np.float64), changed.to_numpy() // 2, spilled.to_numpy()

    def _substep_steps(self, n: int, size: int) -> list:
        """``size`` sub-steps, the j-th of them sub-step number "kj" of the leg: each the blade's push (cut, carry,
        walls), n slippage sweeps in its window, then the load's spill and the parcels' flight; the blade's last
        marks cleared if the block "closes" the leg."""
        push = ("h", "scratch", "target", "wall", "tables", "windows", "k", "blade", "window", "prev", "region",
                "old_region", "wh", "reals", "ints", "floor", "line_cells", "hull_x", "hull_y", "stamp", "spans",
                "mark_before")
        spill = ("h", "target", "wall", "blade", "region", "wh", "reals", "ints", "parts", "quanta", "state", "cursor",
                 "floor", "dt", "elapsed", "spilled", "moving", "stamp", "spans", "mark_after")

        def of(j: int, names: tuple) -> tuple:  # sub-step j's index, and the marks before and after its sweeps
            own = {"k": f"k{j}", "mark_before": f"mark{j}", "mark_after": f"mark{j + 1}"}
            return tuple(own.get(name, name) for name in names)

        return [step for j in range(size) for step in
                [(self.k.push, of(j, push)), *self._sweep_steps(n, suffix=f"@{j}"),
                 (self.k.spill, of(j, spill))]] + [(self.k.unmark, ("wall", "region", "wh", "closes"))]
