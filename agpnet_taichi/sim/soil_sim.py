"""``SoilSim``: the simulator facade. Physical units in and out (m, s, m^3), numpy arrays, B environments.

Every public method validates its input before it touches the state: a bad call raises a ``ValueError`` that
names the parameter and the accepted range, and leaves the simulation as it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..kernels import STORAGES
from ..kernels.runtime import ARCHS
from .backends.light import LightBackend
from .backends.taichi_backend import TaichiBackend
from .config import SimConfig
from .observation import ObservationConfig
from .piles import pile_stamps
from .substeps import plan_leg

BACKENDS = ("taichi", "light")
_DROP_SETTLE_SWEEPS = 10_000
"""Bound on the sweeps that settle a dumped load (a 0.25 m^3 load at 5 cm cells takes a few hundred)."""
_MAX_QUANTA = 2**30
"""Largest |height| in quanta a caller may set: half of int32, leaving room for the loads pushed onto it."""


@dataclass(frozen=True)
class LegResult:
    """What one leg did, per environment."""

    duration: np.ndarray
    """(B,) time (s) the leg took, from the machine spec (load-dependent forward speed in the Taichi backend)."""
    moved_volume: np.ndarray
    """(B,) volume (m^3) that changed place: half the sum of |height change| over the leg's area."""
    spilled_volume: np.ndarray
    """(B,) volume (m^3) that left the blade as particles (always 0 in the light backend)."""


class SoilSim:
    """Height-field soil with blade push and particle spillage, batched over ``num_envs`` environments.

    ``backend="taichi"`` runs the high-fidelity kernels on ``arch`` ("auto" picks cuda, vulkan or metal when
    present, else cpu); ``backend="light"`` is the paper's lightweight numpy model. ``storage`` (Taichi only)
    holds the height grids as "ndarray" (kernels compiled once per process, and cached across processes) or
    "fields" (faster slippage, but every new simulator compiles its kernels anew, about 5 s on two cores: for
    long runs). Both give bit-identical results.
    """

    def __init__(self, config: SimConfig | None = None, num_envs: int = 1, backend: str = "taichi",
                 arch: str = "auto", cpu_threads: int | None = None, storage: str = "ndarray"):
        config = SimConfig() if config is None else config
        if not isinstance(config, SimConfig):
            raise ValueError(f"config must be a SimConfig, got {type(config).__name__}")
        if not (isinstance(num_envs, int) and 1 <= num_envs <= 4096):
            raise ValueError(f"num_envs must be an integer in [1, 4096], got {num_envs!r}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}, got {arch!r}")
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
        self.config = config
        self.num_envs = num_envs
        if backend == "taichi":
            self._impl = TaichiBackend(config, num_envs, arch, cpu_threads, storage)
        else:
            self._impl = LightBackend(config, num_envs)

    @property
    def backend(self) -> str:
        return self._impl.name

    @property
    def arch(self) -> str:
        """Where the kernels run: "cpu", "cuda", "vulkan", "metal", or "numpy" for the light backend."""
        return self._impl.arch

    # ---- conversion and validation ----------------------------------------------------------------------
    def _to_quanta(self, h, name: str, n: int | None = None) -> np.ndarray:
        """(n, H, W) int32 quanta of heights ``h`` (m) given as (H, W) or (n, H, W); n is B by default."""
        n = self.num_envs if n is None else n
        a = np.asarray(h, dtype=np.float64)
        shape = self.config.shape
        if a.shape == shape:
            a = np.broadcast_to(a, (n, *shape))
        if a.shape != (n, *shape):
            raise ValueError(f"{name} must have shape {shape} or {(n, *shape)}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite (no NaN or infinity)")
        q = np.rint(a / self.config.quantum)
        limit = _MAX_QUANTA * self.config.quantum
        if np.any(np.abs(q) > _MAX_QUANTA):
            raise ValueError(f"{name} must lie within +-{limit:.6g} m (2^30 quanta of {self.config.quantum} m)")
        return q.astype(np.int32)

    def _poses(self, pose, name: str, n: int | None = None) -> np.ndarray:
        n = self.num_envs if n is None else n
        p = np.asarray(pose, dtype=np.float64)
        if p.shape == (3,):
            p = np.broadcast_to(p, (n, 3))
        if p.shape != (n, 3) or not np.all(np.isfinite(p)):
            raise ValueError(f"{name} must be finite (x, y, yaw) of shape (3,) or ({n}, 3)")
        width, height = self.config.extent
        if np.any(p[:, 0] < 0) or np.any(p[:, 0] > width) or np.any(p[:, 1] < 0) or np.any(p[:, 1] > height):
            raise ValueError(f"{name} must lie in the site: x in [0, {width:g}] m and y in [0, {height:g}] m")
        return np.ascontiguousarray(p)

    def _env_set(self, envs) -> np.ndarray:
        """Distinct environment indices ``envs`` (every environment when None), in the caller's order."""
        if envs is None:
            return np.arange(self.num_envs)
        e = self._envs(envs, np.size(envs))
        if len(np.unique(e)) != len(e):
            raise ValueError(f"envs must not repeat an environment, got {envs!r}")
        return e

    def _envs(self, envs, n: int) -> np.ndarray:
        e = np.broadcast_to(np.asarray(envs), (n,)).astype(np.int64)
        if np.any(e < 0) or np.any(e >= self.num_envs):
            raise ValueError(f"envs must be environment indices in [0, {self.num_envs - 1}], got {envs!r}")
        return e

    # ---- heights ----------------------------------------------------------------------------------------
    def set_heights(self, h, envs=None) -> None:
        """Set the soil heights (m) of environments ``envs`` (distinct indices, K of them; every environment when
        None): shape (H, W) for each of them or (K, H, W). The other environments keep theirs."""
        e = self._env_set(envs)
        self._impl.set_quanta(self._to_quanta(h, "heights", len(e)), e)

    def heights(self) -> np.ndarray:
        """Soil heights (m), shape (B, H, W), exact multiples of the quantum."""
        return self._impl.get_quanta().astype(np.float64) * self.config.quantum

    def set_target(self, h, envs=None) -> None:
        """Set the target grade H_des (m), the blade never cutting below it (default 0), of ``envs`` as in
        ``set_heights``."""
        e = self._env_set(envs)
        self._impl.set_target(self._to_quanta(h, "target", len(e)), e)

    def target(self) -> np.ndarray:
        return self._impl.get_target().astype(np.float64) * self.config.quantum

    def get_state(self) -> dict:
        """A copy of the whole soil state (heights, target, particles in flight), for ``set_state``."""
        return {"heights": self._impl.get_quanta(), "target": self._impl.get_target(), **self._impl.particle_state()}

    def set_state(self, state: dict) -> None:
        expected = (self.num_envs, *self.config.shape)
        if not isinstance(state, dict) or state.get("heights") is None or state["heights"].shape != expected:
            raise ValueError(f"state must come from get_state() of a simulator with heights {expected}")
        every = np.arange(self.num_envs)
        self._impl.set_quanta(state["heights"], every)
        self._impl.set_target(state["target"], every)
        self._impl.load_particle_state(state)

    # ---- soil in ----------------------------------------------------------------------------------------
    def deposit_piles(self, centers, covariances, volumes, envs=None) -> np.ndarray:
        """Deposit Gaussian piles: centres (N, 2) m, covariances (N, 2, 2) or (2, 2) m^2, volumes (N,) m^3,
        in environments ``envs`` (N,) or every environment when None. Returns the volume added per env (m^3),
        exactly the requested volumes rounded to whole quanta."""
        stamps = pile_stamps(self.config, centers, covariances, volumes)
        if envs is None:  # every pile in every env
            e = np.repeat(np.arange(self.num_envs), len(stamps))
            stamps = stamps * self.num_envs
        else:
            e = self._envs(envs, len(stamps))
        before = self._impl.sum_quanta()
        self._impl.add_stamps(stamps, e)
        return (self._impl.sum_quanta() - before) * self.config.quantum_volume

    def drop(self, x, y, volume, height=1.0, radius=None, envs=None, parcels: int = 64, seed=0) -> np.ndarray:
        """The dumper: release loads of ``volume`` m^3 from ``height`` m above the ground at (x, y), each spread
        over a disc of ``radius`` m (default two cells) as ``parcels`` particles that land and settle around
        the drop. Scalars drop one load in each env of ``envs`` (every env when None); arrays of K loads need
        ``envs`` of K env indices, and ``height``, ``radius`` and ``seed`` may be scalars or K values. Loads in
        one call land together, in one batch. The light backend, which has no particles, deposits Gaussian
        piles of sigma radius / 2 instead. Returns the volume added per env (m^3)."""
        c = self.config
        many = np.ndim(x) > 0 or np.ndim(y) > 0 or np.ndim(volume) > 0
        if many and envs is None:
            raise ValueError("envs must give the env of each load when x, y or volume are arrays")
        if many:
            e = np.asarray(envs, np.int64).ravel()
            e = self._envs(e, e.size)
        else:
            e = np.arange(self.num_envs) if envs is None else np.unique(self._envs(envs, np.size(envs)))
        k = e.size
        try:
            xs, ys, vs, hs, rs, seeds = (np.broadcast_to(np.asarray(v, dtype), (k,)).copy() for v, dtype in (
                (x, float), (y, float), (volume, float), (height, float),
                (2 * c.cell_size if radius is None else radius, float), (seed, np.int64)))
        except ValueError as err:
            raise ValueError(f"x, y, volume, height, radius and seed must be scalars or one value per load ({k})"
                             ) from err
        for name, values in (("volume", vs), ("height", hs), ("radius", rs)):
            if not np.all(np.isfinite(values)) or np.any(values <= 0):
                raise ValueError(f"{name} must be finite and > 0, got {values!r}")
        if not (isinstance(parcels, int) and 1 <= parcels <= c.particle_capacity):
            raise ValueError(f"parcels must be an integer in [1, {c.particle_capacity}], got {parcels!r}")
        width, site_height = c.extent
        if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(ys)) and np.all((xs >= 0) & (xs <= width))
                and np.all((ys >= 0) & (ys <= site_height))):
            raise ValueError(f"drop point (x, y) must lie in the site: x in [0, {width:g}] m and y in "
                             f"[0, {site_height:g}] m")
        if self.backend == "light":
            return self.deposit_piles(np.column_stack([xs, ys]), np.eye(2)[None] * (rs[:, None, None] / 2) ** 2, vs, e)
        ground = self.heights()
        new, quanta = [], []
        for b, xk, yk, vk, hk, rk, sk in zip(e, xs, ys, vs, hs, rs, seeds):
            total = int(round(vk / c.quantum_volume))
            share = np.full(parcels, total // parcels, np.int64)
            share[: total % parcels] += 1
            rng = np.random.default_rng(int(sk))
            r, a = rk * np.sqrt(rng.random(parcels)), 2 * np.pi * rng.random(parcels)
            px, py = np.clip(xk + r * np.cos(a), 0, c.extent[0]), np.clip(yk + r * np.sin(a), 0, c.extent[1])
            z = ground[b, np.clip((py / c.cell_size).astype(int), 0, c.shape[0] - 1),
                       np.clip((px / c.cell_size).astype(int), 0, c.shape[1] - 1)] + hk
            zero = np.zeros(parcels)
            new.append(np.stack([px, py, z, zero, zero, zero], axis=-1))
            quanta.append(share)
        taken = self._impl.spawn(np.concatenate(new), np.repeat(e, parcels), np.concatenate(quanta))
        self._impl.particles_to_rest()
        # The landed parcels stand in columns: let them slide into cones, near the drops only.
        reach = (3 * vs / (math.pi * math.tan(c.repose_angle))) ** (1 / 3) + rs + 2 * c.cell_size
        windows = np.zeros((self.num_envs, 4), np.int32)
        for b in np.unique(e):
            mine = e == b
            windows[b] = self._cell_box((xs - reach)[mine].min(), (xs + reach)[mine].max(),
                                        (ys - reach)[mine].min(), (ys + reach)[mine].max())
        self._impl.settle(_DROP_SETTLE_SWEEPS, windows)
        return taken * c.quantum_volume

    def _cell_box(self, x0: float, x1: float, y0: float, y1: float) -> list[int]:
        """The cell window [i0, i1, j0, j1) over a rectangle (m), clamped to the site."""
        dx, (nrow, ncol) = self.config.cell_size, self.config.shape
        return [int(np.clip(np.floor(y0 / dx), 0, nrow)), int(np.clip(np.ceil(y1 / dx), 0, nrow)),
                int(np.clip(np.floor(x0 / dx), 0, ncol)), int(np.clip(np.ceil(x1 / dx), 0, ncol))]

    # ---- dynamics ---------------------------------------------------------------------------------------
    def settle(self, max_sweeps: int = 10_000, envs=None) -> int:
        """Relax slopes steeper than the repose angle in ``envs`` (indices; all when None) until no soil moves or
        ``max_sweeps`` sweeps; returns the number of sweeps that moved soil (0 when already stable; always 0 in
        the light backend). The other environments are left exactly as they are."""
        if not (isinstance(max_sweeps, int) and 0 <= max_sweeps <= 10_000_000):
            raise ValueError(f"max_sweeps must be an integer in [0, 10000000], got {max_sweeps!r}")
        e = np.arange(self.num_envs) if envs is None else self._envs(envs, np.size(envs))
        width, height = self.config.extent
        windows = np.zeros((self.num_envs, 4), np.int32)
        windows[e] = self._cell_box(0.0, width, 0.0, height)
        return self._impl.settle(max_sweeps, windows)

    def drive(self, start, end, blade_down: bool = True) -> LegResult:
        """Drive one leg per environment from pose ``start`` to pose ``end`` ((x, y, yaw), shape (3,) or (B, 3),
        m and rad). The blade grades when it is down and the leg goes forward."""
        s, e = self._poses(start, "start"), self._poses(end, "end")
        plan = plan_leg(self.config, s, e, bool(blade_down))
        graded_time, moved, spilled = self._impl.drive(plan)
        qv = self.config.quantum_volume
        return LegResult(plan.fixed_time + graded_time, moved * qv, spilled * qv)

    # ---- observation -----------------------------------------------------------------------------------
    def observe(self, poses, config=None, envs=None) -> np.ndarray:
        """The agent's ego-centric view at ``poses`` ((x, y, yaw), shape (3,) or (B, 3), m and rad, in the site):
        float32 (B, *config.shape) (of environments ``envs`` only, K distinct indices, when given: poses (3,) or
        (K, 3), the result (K, *config.shape)), channel 0 the mean of clip((H - H_des) / dh_range, -1, 1) per down-sampled
        pixel, channel 1 the fraction of it outside the site. ``config`` is an ``ObservationConfig`` (default
        when None); the geometry is documented in ``agpnet_taichi.sim.observation``."""
        config = ObservationConfig() if config is None else config
        if not isinstance(config, ObservationConfig):
            raise ValueError(f"config must be an ObservationConfig, got {type(config).__name__}")
        config.clip_quanta(self.config.quantum)  # dh_range of at least one quantum
        e = self._env_set(envs)
        return self._impl.observe(self._poses(poses, "poses", len(e)), config, e)

    # ---- measurements -----------------------------------------------------------------------------------
    def total_quanta(self) -> np.ndarray:
        """Exact soil content per env in quanta: the height field plus the particles in flight."""
        return self._impl.sum_quanta() + self._impl.particle_quanta()

    def total_volume(self) -> np.ndarray:
        """Soil volume per env (m^3) above the datum 0, particles in flight included."""
        return self.total_quanta() * self.config.quantum_volume

    def _sum_above(self, target, tolerance) -> tuple[np.ndarray, np.ndarray]:
        """Quanta more than ``tolerance`` (m) above ``target`` (the simulator's own target grade when None) and
        the cells above it."""
        if not (isinstance(tolerance, (int, float, np.floating)) and math.isfinite(tolerance)
                and 0 <= tolerance <= 1e3):
            raise ValueError(f"tolerance must be a finite number in [0, 1000] (m), got {tolerance!r}")
        offset = self.config.quanta(float(tolerance))
        return self._impl.sum_above(None if target is None else self._to_quanta(target, "target"), offset)

    def volume_above(self, target=None, tolerance: float = 0.0) -> np.ndarray:
        """Volume (m^3) per env of the soil more than ``tolerance`` (m) above ``target`` (m, default the
        simulator's target grade): sum of max(H - target - tolerance, 0) over the cells."""
        return self.left_above(target, tolerance)[0]

    def mean_height_above(self, target=None, tolerance: float = 0.0) -> np.ndarray:
        """Mean height (m) above ``target`` + ``tolerance`` over the cells that are above it (0 where none is)."""
        return self.left_above(target, tolerance)[1]

    def left_above(self, target=None, tolerance: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(``volume_above``, ``mean_height_above``) from one reduction: the grading metrics of every step."""
        total, cells = self._sum_above(target, tolerance)
        mean = np.where(cells > 0, total / np.maximum(cells, 1), 0.0) * self.config.quantum
        return total * self.config.quantum_volume, mean

    def max_slope(self) -> np.ndarray:
        """Steepest slope (deg) per env between 8-neighbours."""
        ratio = self._impl.max_slope().astype(np.float64) * self.config.quantum / self.config.cell_size
        return np.degrees(np.arctan(ratio))
