"""Scenarios: the first state of a grading episode and the dumper's schedule, seeded, in pure numpy.

``make_scenario(name, sim_config, config, rng)`` builds a :class:`Scenario` (natural ground, target, Gaussian
piles, the dozer's start pose, the dumper's drops); ``apply_scenario`` puts it into a ``SoilSim``
(``apply_scenarios``: one scenario per environment, in one batch) and ``apply_dump`` performs one drop of the
dumper through ``SoilSim.drop``. All randomness comes from the numpy
``Generator`` passed in: the same seed gives the same scenario, bit for bit.

Geometry (all scenarios). x runs along the site's columns, y along its rows, in metres from the site's corner.
The dozer starts near the low-x side facing +x (yaw 0): its reference point (the middle of the tracks) sits
``start_margin`` ahead of the half length of the tracks, so the whole machine is inside the site, and its blade's
cutting edge is ``machine.blade_offset`` further ahead, at ``blade_x``. The piles lie ahead of the blade, in a
lattice of ``rows`` rows across the dozer's path (each row a line of constant x, the first ``front_gap`` ahead of
the blade, the next ones ``row_spacing`` further) and ``cols`` columns (evenly across the site's width unless
``col_spacing`` is set), every centre jittered by up to ``jitter``.

Heights and target. The natural ground is the datum, height 0. The target H_des is ``target_height`` over the
area to be built and the natural ground elsewhere: in Init and a random scenario without a platform, the area
ahead of the blade's start (x >= ``blade_x``; behind it, where the dozer stands and drives in, the target is the
ground itself); where a graded platform exists (Continuous, Edge, some random scenarios), the whole site, the
platform included. So ``SoilSim.volume_above()`` with the scenario's target measures exactly the soil still to be
graded: the part of the piles above H_des, nothing of the natural ground, and the soil below H_des is fill that
the dozer spreads to build the platform. Heights and target are exact multiples of the simulator's quantum.

- ``random`` (training): a random number of piles (``random_piles``) at uniform random positions ahead of the
  blade, random sizes, the dozer at a random y; with probability ``random_platform_prob`` it stands on a platform
  at H_des that ends up to ``platform_ahead`` ahead of its blade. No dumper.
- ``init`` (paper Fig. 2a): flat natural ground, no cell at H_des (no graded area); the dozer must build an
  incline up to H_des. ``rows`` rows of piles lie ahead; the dumper adds ``dump_rows`` more rows beyond them, one
  row after every ``dump_every`` actions.
- ``continuous`` (Fig. 2b): a platform at H_des from x = 0 to ``platform_ahead`` ahead of the blade, under and
  behind the dozer; the rows of piles are dumped at its edge (the first row on it), natural ground beyond; the
  dumper adds rows as in Init. The dozer pushes them forward and extends the platform.
- ``edge`` (Fig. 2c): the platform covers ``edge_graded_fraction`` of the site's length; the final row of piles
  is dumped at its edge (centres at the edge), and ``edge_leftovers`` small leftover bumps lie on the platform
  ahead of the blade (never under the dozer). No dumper: the dozer pushes the last row over the edge (a
  decline) into the strip still at natural ground, and smooths the leftovers.

``Scenario.graded`` marks the graded surface at the start: the cells whose natural ground (``base``) already
stands at a target of H_des > 0, regardless of the piles deposited on top of it. (A pile's flank may cross
H_des in Init; that is no graded area.)

``ScenarioConfig`` defaults suit the full-size small dozer (``SimConfig.small_dozer``) on a 128 x 128 site of
5 cm cells (6.4 m x 6.4 m); ``ScenarioConfig.prototype()`` scales them for the 1:9 prototype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..checks import is_int, is_number
from ..sim.config import SimConfig
from ..sim.piles import REACH_SIGMAS

SCENARIOS = ("random", "init", "continuous", "edge")



def _fail(name: str, accepted: str, value) -> None:
    raise ValueError(f"{name} must be {accepted}, got {value!r}")


@dataclass(frozen=True)
class ScenarioConfig:
    """What a scenario holds, in metres and m^3. Validated on construction; ``check(sim_config)`` validates it
    against a site (``make_scenario`` calls it)."""

    target_height: float = 0.1
    """H_des (m): the height of the platform to build, above the natural ground (datum 0)."""
    rows: int = 2
    """Rows of piles at the start of Init and Continuous (each row across the dozer's path, constant x)."""
    cols: int = 3
    """Piles per row (columns, along y)."""
    volume_range: tuple[float, float] = (0.08, 0.2)
    """(low, high) volume (m^3) of one pile, drawn uniformly. The small dozer's blade holds 1.38 m^3. With the
    defaults, the soil of Init and Continuous (piles and dumps) is 20-34 % of the room below the target on the
    environment's default 128 x 192 site (82 % at most on a 128^2 one), so that an episode can be done."""
    sigma_range: tuple[float, float] = (0.2, 0.35)
    """(low, high) standard deviation (m) of a pile's Gaussian along each of its principal axes, drawn
    uniformly and independently; the axes take a uniform random orientation."""
    row_spacing: float = 0.9
    """Distance (m) along x between successive rows of the lattice (the dumper's rows included)."""
    col_spacing: float | None = None
    """Distance (m) along y between the columns of the lattice, centred on the site; None spreads them evenly
    across the site's width (the site width divided by ``cols``)."""
    jitter: float = 0.1
    """Each lattice centre moves by a uniform random offset in [-jitter, jitter] (m) along x and along y."""
    front_gap: float = 0.6
    """Distance (m) along x from the blade's cutting edge at the start to the first row of piles (its centres
    before jitter; also the nearest a random pile's centre comes to the blade)."""
    start_margin: float = 0.1
    """Clearance (m) between the rear of the tracks at the start and the site's low-x edge."""
    site_margin: float = 0.2
    """Smallest distance (m) from a pile's centre (or a drop point) to the site's edges at high x and along y."""
    platform_ahead: float = 0.9
    """Continuous: the platform at H_des ends this far (m) ahead of the blade's start; the random scenario's
    platform, when it has one, ends a uniform random distance in [0, platform_ahead] ahead of the blade."""
    dump_rows: int = 1
    """Rows of piles the dumper adds during Init and Continuous episodes, beyond the initial rows; 0 for none."""
    dump_every: int = 4
    """The dumper drops its k-th row (k = 1, 2, ...) after action k * dump_every of the episode."""
    dump_volume: float = 0.1
    """Volume (m^3) of each pile the dumper drops."""
    dump_height: float = 1.0
    """Height (m) above the ground from which the dumper releases its soil."""
    dump_radius: float = 0.25
    """Radius (m) of the disc over which one drop's soil is released."""
    edge_graded_fraction: float = 0.7
    """Edge: the share of the site's length (x, from x = 0) already graded at H_des; in [0.5, 1)."""
    edge_leftovers: tuple[int, int] = (2, 5)
    """Edge: (low, high) number of leftover bumps on the platform, inclusive, drawn uniformly."""
    leftover_volume_range: tuple[float, float] = (0.005, 0.03)
    """Edge: (low, high) volume (m^3) of one leftover bump."""
    leftover_sigma_range: tuple[float, float] = (0.08, 0.15)
    """Edge: (low, high) standard deviation (m) of a leftover bump's Gaussian along each principal axis."""
    random_piles: tuple[int, int] = (1, 8)
    random_volume_range: tuple[float, float] = (0.1, 0.3)
    """Random: (low, high) volume (m^3) of one pile, drawn uniformly; larger than ``volume_range``, so that a
    training site rarely starts with nothing above the target."""
    """Random: (low, high) number of piles, inclusive, drawn uniformly."""
    random_platform_prob: float = 0.5
    """Random: the probability that the dozer starts on a platform at H_des rather than on natural ground."""

    def __post_init__(self) -> None:
        if not (is_number(self.target_height) and self.target_height > 0):
            _fail("target_height", "a finite number > 0 (m)", self.target_height)
        for name, low in (("rows", 1), ("cols", 1), ("dump_rows", 0), ("dump_every", 1)):
            value = getattr(self, name)
            if not (is_int(value) and low <= value <= 1000):
                _fail(name, f"an integer in [{low}, 1000]", value)
        for name in ("row_spacing", "dump_volume", "dump_height", "dump_radius"):
            value = getattr(self, name)
            if not (is_number(value) and value > 0):
                _fail(name, "a finite number > 0", value)
        for name in ("front_gap", "start_margin", "site_margin", "platform_ahead", "jitter"):
            value = getattr(self, name)
            if not (is_number(value) and value >= 0):
                _fail(name, "a finite number >= 0 (m)", value)
        if self.col_spacing is not None and not (is_number(self.col_spacing) and self.col_spacing > 0):
            _fail("col_spacing", "None or a finite number > 0 (m)", self.col_spacing)
        for name in ("volume_range", "sigma_range", "leftover_volume_range", "leftover_sigma_range",
                     "random_volume_range"):
            value = tuple(getattr(self, name)) if isinstance(getattr(self, name), (tuple, list)) else None
            if not (value is not None and len(value) == 2 and all(is_number(v) for v in value)
                    and 0 < value[0] <= value[1]):
                _fail(name, "a pair (low, high) of finite numbers with 0 < low <= high", getattr(self, name))
            object.__setattr__(self, name, (float(value[0]), float(value[1])))
        for name, low in (("edge_leftovers", 0), ("random_piles", 1)):
            value = tuple(getattr(self, name)) if isinstance(getattr(self, name), (tuple, list)) else None
            if not (value is not None and len(value) == 2 and all(is_int(v) for v in value)
                    and low <= value[0] <= value[1] <= 1000):
                _fail(name, f"a pair (low, high) of integers with {low} <= low <= high <= 1000",
                      getattr(self, name))
            object.__setattr__(self, name, (int(value[0]), int(value[1])))
        if not (is_number(self.edge_graded_fraction) and 0.5 <= self.edge_graded_fraction < 1):
            _fail("edge_graded_fraction", "in [0.5, 1)", self.edge_graded_fraction)
        if not (is_number(self.random_platform_prob) and 0 <= self.random_platform_prob <= 1):
            _fail("random_platform_prob", "in [0, 1]", self.random_platform_prob)
        if self.jitter > self.row_spacing / 2:
            _fail("jitter", f"<= row_spacing / 2 ({self.row_spacing / 2:g} m), so that rows keep their order",
                  self.jitter)

    @classmethod
    def prototype(cls, scale: float = 9.0, **changes) -> ScenarioConfig:
        """The defaults scaled for the 1:9 prototype (``SimConfig.prototype``): lengths by 1/scale, volumes by
        1/scale^3; ``changes`` then override fields."""
        if not (is_number(scale) and scale > 0):
            _fail("scale", "a finite number > 0", scale)
        full, s = cls(), 1.0 / scale
        lengths = ("target_height", "row_spacing", "jitter", "front_gap", "start_margin", "site_margin",
                   "platform_ahead", "dump_height", "dump_radius")
        scaled = {name: getattr(full, name) * s for name in lengths}
        for name, power in (("volume_range", 3), ("sigma_range", 1), ("leftover_volume_range", 3),
                            ("leftover_sigma_range", 1), ("random_volume_range", 3)):
            scaled[name] = tuple(v * s**power for v in getattr(full, name))
        scaled["dump_volume"] = full.dump_volume * s**3
        return replace(full, **{**scaled, **changes})

    def with_(self, **changes) -> ScenarioConfig:
        return replace(self, **changes)

    def check(self, sim_config: SimConfig) -> None:
        """Raise a ``ValueError`` naming the field when the scenarios do not fit ``sim_config``'s site: the
        machine, every lattice row (the dumper's included), the columns, the Edge platform and the leftovers."""
        _layout(sim_config, self)


@dataclass(frozen=True)
class Dump:
    """One drop of the dumper: ``volume`` m^3 released ``height`` m above the ground at (x, y) m, over a disc of
    ``radius`` m, once the episode's action number ``after_action`` (1-based) is done."""

    after_action: int
    x: float
    y: float
    volume: float
    height: float
    radius: float


@dataclass(frozen=True)
class Scenario:
    """The first state of an episode (arrays read-only, metres). See the module's docstring for conventions."""

    name: str
    base: np.ndarray
    """(H, W) heights (m) before the piles: the platform at H_des where there is one, natural ground (0)."""
    target: np.ndarray
    """(H, W) target grade H_des (m): ``target_height`` over the area to build, the natural ground elsewhere."""
    centers: np.ndarray
    """(N, 2) pile centres (x, y) in m."""
    covariances: np.ndarray
    """(N, 2, 2) pile covariances (m^2)."""
    volumes: np.ndarray
    """(N,) pile volumes (m^3)."""
    pose: np.ndarray
    """(3,) the dozer's start pose (x, y, yaw) in m and rad, facing the piles (yaw 0, towards +x)."""
    dumps: tuple[Dump, ...]
    """The dumper's schedule, in order of ``after_action``; empty without a dumper."""
    graded: np.ndarray
    """(H, W) bool: the area already graded at the start (ground at a target of H_des > 0)."""

    @property
    def pile_volume(self) -> float:
        """Total volume (m^3) of the piles at the start."""
        return float(self.volumes.sum())

    @property
    def dump_volume(self) -> float:
        """Total volume (m^3) the dumper adds over the episode."""
        return float(sum(d.volume for d in self.dumps))

    def dumps_after(self, action: int) -> tuple[Dump, ...]:
        """The drops due once action number ``action`` (1-based) is done."""
        return tuple(d for d in self.dumps if d.after_action == action)


# ---- geometry ---------------------------------------------------------------------------------------------
def machine_corners(sim_config: SimConfig, pose) -> np.ndarray:
    """(4, 2) corners (x, y) in m of the machine's footprint at ``pose``: the tracks' length centred on the
    reference point (reaching forward to the blade when it sticks out further), the blade's width across."""
    m = sim_config.machine
    x, y, yaw = (float(v) for v in pose)
    back, front, half = -m.length / 2, max(m.length / 2, m.blade_offset), m.blade.width / 2
    local = np.array([[back, -half], [back, half], [front, half], [front, -half]])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], axis=1)


def pose_fits(sim_config: SimConfig, pose) -> bool:
    """Whether the whole machine (tracks and blade) at ``pose`` lies in the site."""
    corners = machine_corners(sim_config, pose)
    width, height = sim_config.extent
    return bool(np.all(corners >= 0) and np.all(corners[:, 0] <= width) and np.all(corners[:, 1] <= height))


@dataclass(frozen=True)
class _Layout:
    pose_x: float
    pose_y: float
    blade_x: float
    row_x: np.ndarray  # the lattice rows: the initial ones, then the dumper's
    col_y: np.ndarray
    platform_edge: float  # Continuous
    edge_x: float  # Edge


def _layout(sc: SimConfig, cfg: ScenarioConfig) -> _Layout:
    if not isinstance(sc, SimConfig):
        _fail("sim_config", "a SimConfig", type(sc).__name__)
    if not isinstance(cfg, ScenarioConfig):
        _fail("config", "a ScenarioConfig", type(cfg).__name__)
    m, (width, height) = sc.machine, sc.extent
    pose_x, pose_y = m.length / 2 + cfg.start_margin, height / 2
    if not pose_fits(sc, (pose_x, pose_y, 0.0)):
        _fail("start_margin", f"small enough for the machine ({m.length:g} m long, {m.blade.width:g} m wide) to "
              f"fit the {width:g} m x {height:g} m site", cfg.start_margin)
    blade_x = pose_x + m.blade_offset
    lo_x, hi_x = blade_x + cfg.front_gap, width - cfg.site_margin
    if lo_x > hi_x:
        _fail("front_gap", f"<= {hi_x - blade_x:g} m (the room between the blade at x = {blade_x:g} m and the "
              f"site's end less site_margin)", cfg.front_gap)
    row_x = lo_x + cfg.row_spacing * np.arange(cfg.rows + cfg.dump_rows)
    if row_x[cfg.rows - 1] + cfg.jitter > hi_x:
        _fail("rows", f"at most {int((hi_x - cfg.jitter - lo_x) // cfg.row_spacing) + 1} for row_spacing "
              f"{cfg.row_spacing:g} m on a site {width:g} m long", cfg.rows)
    if cfg.dump_rows and row_x[-1] + cfg.jitter > hi_x:
        _fail("dump_rows", f"at most {int((hi_x - cfg.jitter - lo_x) // cfg.row_spacing) + 1 - cfg.rows}: the "
              f"dumper's rows must fit the site ({width:g} m long) beyond the {cfg.rows} initial rows", cfg.dump_rows)
    if height - 2 * cfg.site_margin < 0:
        _fail("site_margin", f"<= half the site's width ({height / 2:g} m)", cfg.site_margin)
    spacing = height / cfg.cols if cfg.col_spacing is None else cfg.col_spacing
    col_y = height / 2 + spacing * (np.arange(cfg.cols) - (cfg.cols - 1) / 2)
    if col_y[0] - cfg.jitter < cfg.site_margin or col_y[-1] + cfg.jitter > height - cfg.site_margin:
        name = "cols" if cfg.col_spacing is None else "col_spacing"
        _fail(name, f"such that the {cfg.cols} columns, {spacing:g} m apart with jitter {cfg.jitter:g} m, keep "
              f"site_margin ({cfg.site_margin:g} m) from the site's sides (y in [0, {height:g}] m)",
              getattr(cfg, name))
    platform_edge = blade_x + cfg.platform_ahead
    if platform_edge > width:
        _fail("platform_ahead", f"<= {width - blade_x:g} m (the room ahead of the blade)", cfg.platform_ahead)
    edge_x = cfg.edge_graded_fraction * width
    if not (lo_x <= edge_x <= hi_x):
        _fail("edge_graded_fraction", f"in [{lo_x / width:.3g}, {hi_x / width:.3g}] on this site: the final row at "
              f"the platform's edge lies at least front_gap ahead of the blade and site_margin inside the site",
              cfg.edge_graded_fraction)
    if cfg.target_height < sc.quantum:
        _fail("target_height", f">= one height quantum ({sc.quantum:g} m)", cfg.target_height)
    for name in ("volume_range", "leftover_volume_range", "random_volume_range"):
        if getattr(cfg, name)[0] < sc.quantum_volume:
            _fail(name, f"at least one quantum ({sc.quantum_volume:g} m^3) at its low end", getattr(cfg, name))
    if cfg.dump_volume < sc.quantum_volume:
        _fail("dump_volume", f">= one quantum ({sc.quantum_volume:g} m^3)", cfg.dump_volume)
    return _Layout(pose_x, pose_y, blade_x, row_x, col_y, platform_edge, edge_x)


# ---- generation -------------------------------------------------------------------------------------------
def _covariances(rng: np.random.Generator, n: int, sigma_range: tuple[float, float]) -> np.ndarray:
    sig = rng.uniform(*sigma_range, size=(n, 2))
    angle = rng.uniform(0.0, np.pi, size=n)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (n, 2, 2)
    cov = rot @ (sig[:, :, None] ** 2 * np.eye(2)) @ np.swapaxes(rot, 1, 2)
    return (cov + np.swapaxes(cov, 1, 2)) / 2  # exactly symmetric


def _lattice(rng: np.random.Generator, cfg: ScenarioConfig, row_x: np.ndarray, col_y: np.ndarray) -> np.ndarray:
    xs, ys = np.meshgrid(row_x, col_y, indexing="ij")
    centers = np.stack([xs.ravel(), ys.ravel()], axis=1)
    return centers + rng.uniform(-cfg.jitter, cfg.jitter, size=centers.shape)


def _piles(rng: np.random.Generator, cfg: ScenarioConfig, centers: np.ndarray, volume_range=None):
    n = len(centers)
    covs = _covariances(rng, n, cfg.sigma_range)
    return centers, covs, rng.uniform(*(cfg.volume_range if volume_range is None else volume_range), size=n)


def _leftovers(rng: np.random.Generator, sc: SimConfig, cfg: ScenarioConfig, lay: _Layout, pose: np.ndarray):
    """Small bumps on the Edge platform ahead of the blade (a forward push can reach them; behind it, a bump
    by the site's low-x border could not be pushed anywhere), kept ``REACH_SIGMAS`` sigmas clear of the
    dozer's footprint."""
    n = int(rng.integers(cfg.edge_leftovers[0], cfg.edge_leftovers[1] + 1))
    _, height = sc.extent
    corners = machine_corners(sc, pose)
    clear = REACH_SIGMAS * cfg.leftover_sigma_range[1]
    fx0, fy0 = corners.min(0) - clear
    fx1, fy1 = corners.max(0) + clear
    centers = np.zeros((0, 2))
    for _ in range(100):
        if len(centers) >= n:
            break
        cand = np.stack([rng.uniform(min(lay.blade_x + clear, lay.edge_x), lay.edge_x, 64),
                         rng.uniform(cfg.site_margin, height - cfg.site_margin, 64)], axis=1)
        free = ~((cand[:, 0] >= fx0) & (cand[:, 0] <= fx1) & (cand[:, 1] >= fy0) & (cand[:, 1] <= fy1))
        centers = np.concatenate([centers, cand[free]])
    if len(centers) < n:
        _fail("edge_leftovers", "(0, 0) on this site: the platform has no room for leftovers away from the dozer",
              cfg.edge_leftovers)
    centers = centers[:n]
    return centers, _covariances(rng, n, cfg.leftover_sigma_range), rng.uniform(*cfg.leftover_volume_range, size=n)


def _dumps(rng: np.random.Generator, cfg: ScenarioConfig, lay: _Layout) -> tuple[Dump, ...]:
    out = []
    for k in range(cfg.dump_rows):
        centers = _lattice(rng, cfg, lay.row_x[cfg.rows + k: cfg.rows + k + 1], lay.col_y)
        out += [Dump((k + 1) * cfg.dump_every, float(x), float(y), cfg.dump_volume, cfg.dump_height, cfg.dump_radius)
                for x, y in centers]
    return tuple(out)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def scenario_names(scenario) -> tuple[str, ...]:
    """``scenario`` as a tuple of names: one name of ``SCENARIOS``, or a non-empty sequence of them (a mixed
    batch: env i of a vector env plays the (i mod n)-th; ``GradingCore``)."""
    names = (scenario,) if isinstance(scenario, str) else tuple(scenario) if isinstance(scenario, (list, tuple)) \
        else None
    if not names or any(n not in SCENARIOS for n in names):
        raise ValueError(f"scenario must be one of {SCENARIOS} or a non-empty sequence of them, got {scenario!r}")
    return names


def make_scenario(name: str, sim_config: SimConfig, config: ScenarioConfig | None = None,
                  rng: np.random.Generator | int | None = None) -> Scenario:
    """Build scenario ``name`` (one of ``SCENARIOS``) for ``sim_config``'s site, every random draw from ``rng``
    (a numpy Generator, or an integer seed; None is seed 0)."""
    if name not in SCENARIOS:
        raise ValueError(f"scenario must be one of {SCENARIOS}, got {name!r}")
    cfg = ScenarioConfig() if config is None else config
    if rng is None or is_int(rng):
        rng = np.random.default_rng(0 if rng is None else int(rng))
    if not isinstance(rng, np.random.Generator):
        _fail("rng", "a numpy.random.Generator or an integer seed", rng)
    lay = _layout(sim_config, cfg)
    nrow, ncol = sim_config.shape
    width, height = sim_config.extent
    x_cells = (np.arange(ncol) + 0.5) * sim_config.cell_size
    h_des = round(cfg.target_height / sim_config.quantum) * sim_config.quantum
    pose = np.array([lay.pose_x, lay.pose_y, 0.0])
    dumps: tuple[Dump, ...] = ()

    if name == "random":
        half = sim_config.machine.blade.width / 2
        pose[1] = rng.uniform(half, height - half) if height > 2 * half else height / 2
        platform = lay.blade_x + rng.uniform(0.0, cfg.platform_ahead) if rng.random() < cfg.random_platform_prob \
            else None
        n = int(rng.integers(cfg.random_piles[0], cfg.random_piles[1] + 1))
        centers = np.stack([rng.uniform(lay.blade_x + cfg.front_gap, width - cfg.site_margin, n),
                            rng.uniform(cfg.site_margin, height - cfg.site_margin, n)], axis=1)
        centers, covs, volumes = _piles(rng, cfg, centers, cfg.random_volume_range)
    elif name in ("init", "continuous"):
        platform = lay.platform_edge if name == "continuous" else None
        centers, covs, volumes = _piles(rng, cfg, _lattice(rng, cfg, lay.row_x[: cfg.rows], lay.col_y))
        dumps = _dumps(rng, cfg, lay)
    else:  # edge
        platform = lay.edge_x
        row = _lattice(rng, cfg, np.array([lay.edge_x]), lay.col_y)
        row[:, 0] = np.clip(row[:, 0], lay.blade_x + cfg.front_gap, width - cfg.site_margin)
        centers, covs, volumes = _piles(rng, cfg, row)
        bumps = _leftovers(rng, sim_config, cfg, lay, pose)
        centers, covs, volumes = (np.concatenate([a, b]) for a, b in zip((centers, covs, volumes), bumps))

    built = np.ones(ncol, bool) if platform is not None else x_cells >= lay.blade_x
    on_platform = x_cells < platform if platform is not None else np.zeros(ncol, bool)
    base = np.broadcast_to(np.where(on_platform, h_des, 0.0), (nrow, ncol))
    target = np.broadcast_to(np.where(built, h_des, 0.0), (nrow, ncol))
    graded = (base == target) & (target > 0)
    return Scenario(name, _readonly(base.copy()), _readonly(target.copy()), _readonly(centers.reshape(-1, 2)),
                    _readonly(covs.reshape(-1, 2, 2)), _readonly(volumes.reshape(-1)), _readonly(pose), dumps,
                    _readonly(graded.copy()))


# ---- into the simulator -----------------------------------------------------------------------------------
def _env_index(sim, env) -> None:
    if env is not None and not (is_int(env) and 0 <= env < sim.num_envs):
        _fail("env", f"None or an environment index in [0, {sim.num_envs - 1}]", env)


def apply_scenario(sim, scenario: Scenario, env: int | None = None, settle: bool = True) -> np.ndarray:
    """Put ``scenario`` into ``sim`` (a ``SoilSim``) in environment ``env`` (every environment when None; the
    others keep their state): ``apply_scenarios`` with one scenario."""
    _env_index(sim, env)
    envs = list(range(sim.num_envs)) if env is None else [env]
    return apply_scenarios(sim, [scenario] * len(envs), envs, settle)


def apply_scenarios(sim, scenarios, envs, settle: bool = True) -> np.ndarray:
    """Put scenario k of ``scenarios`` into environment ``envs[k]`` of ``sim`` (a ``SoilSim``), all at once: heights
    to ``base``, target to ``target`` (one upload each), then every pile in one deposit. The other environments
    keep their state. Returns the pile volume added per environment (m^3), exactly the piles' volumes rounded to
    whole quanta.

    With ``settle`` the soil then relaxes to the angle of repose (``SoilSim.settle``, in ``envs`` only, in one
    batched settle; mass exact, a no-op in the light backend): a Gaussian pile of volume V and sigma s is steeper
    than repose where V > 2 pi s^3 tan(repose) e^0.5, as most default piles are. Environments settle
    independently, so each ends exactly as it would alone. The dozer's pose and the dumps are the caller's (the
    environment's) to use. Particles in flight, if any, are left as they are."""
    scenarios = list(scenarios)
    if not scenarios:
        _fail("scenarios", "a non-empty list of Scenario", scenarios)
    for sc in scenarios:
        if not isinstance(sc, Scenario):
            _fail("scenarios", "a list of Scenario", type(sc).__name__)
        if sc.base.shape != sim.config.shape:
            _fail("scenarios", f"made for the simulator's site shape {sim.config.shape}", sc.base.shape)
    envs = list(envs)
    if len(envs) != len(scenarios):
        _fail("envs", f"one environment index per scenario ({len(scenarios)})", envs)
    for env in envs:
        _env_index(sim, env)
    if len(set(envs)) != len(envs):
        _fail("envs", "distinct environment indices", envs)
    sim.set_heights(np.stack([sc.base for sc in scenarios]), envs=envs)
    sim.set_target(np.stack([sc.target for sc in scenarios]), envs=envs)
    added = np.zeros(sim.num_envs)
    pile_envs = np.concatenate([np.full(len(sc.volumes), env) for sc, env in zip(scenarios, envs)])
    if len(pile_envs):
        added = sim.deposit_piles(np.concatenate([sc.centers for sc in scenarios]),
                                  np.concatenate([sc.covariances for sc in scenarios]),
                                  np.concatenate([sc.volumes for sc in scenarios]), envs=pile_envs)
    if settle:
        sim.settle(envs=envs)
    return added


def apply_dump(sim, dump: Dump, env: int | None = None, seed: int = 0, parcels: int = 64) -> np.ndarray:
    """Perform one drop of the dumper in ``sim`` (environment ``env``, every one when None) through
    ``SoilSim.drop``; ``seed`` places the parcels. Returns the volume added per environment (m^3): the dump's
    volume rounded to whole quanta where it was dropped, 0 elsewhere. ``SoilSim.drop`` lets the landed soil
    settle around the drop point."""
    if not isinstance(dump, Dump):
        _fail("dump", "a Dump", type(dump).__name__)
    _env_index(sim, env)
    if not (is_int(parcels) and parcels >= 1):
        _fail("parcels", "an integer >= 1", parcels)
    return sim.drop(dump.x, dump.y, dump.volume, height=dump.height, radius=dump.radius,
                    envs=None if env is None else [env], parcels=int(parcels), seed=seed)


__all__ = ["SCENARIOS", "Dump", "Scenario", "ScenarioConfig", "apply_dump", "apply_scenario", "apply_scenarios",
           "machine_corners", "make_scenario", "pose_fits"]
