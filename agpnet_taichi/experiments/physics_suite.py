"""Physical validation suite: the soil model against physical references (``agpnet fidelity --physics``).

``physics_report`` runs five scenarios in each backend and returns a JSON-serializable dict with a list of
checks, each ``{"name", "backend", "reference", "measured", "error", "unit", "tolerance", "pass", "note"}``;
``physics_markdown`` renders it. What each check measures, and why each tolerance is what it is, is written in
``docs/fidelity_physics.md``. ``pass`` is True/False where the check applies and None where the backend does not
model the effect (the light backend has no slippage, no capacity limit and no side spill): then ``measured`` is
the number it gives where there is one, for comparison, and ``note`` says why.

The scenarios are built from one ``SimConfig`` (default ``SimConfig.small_dozer()``): its repose angle,
quantum, cell size and machine. Grids are sized in cells or in blade dimensions, so a small config (the 1:9
prototype at 1 cm cells) runs the same suite in seconds.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..env import EnvConfig
from ..sim import BACKENDS, SoilSim
from ..sim.config import SimConfig
from .rollout import run_episodes

__all__ = [
    "cone_slopes",
    "flank_slope",
    "physics_markdown",
    "physics_report",
    "sensitivity_markdown",
    "sensitivity_sweep",
    "slope_tolerance",
]

SANDBOX_PILE = "data/real_sandbox/kinect_v2_depth_pile.npy"
"""The real pile's depth frame, relative to the shared folder."""
FLANK_BAND = (0.2, 0.8)
"""The part of a flank that is fitted: heights between these fractions of the apex height (the rounded apex and
the toe, each resolved to about one cell, are left out)."""
CONE_RADIUS_CELLS = 20
"""Radius (cells) of the cone the settled column and the dumped pile should form."""
SANDBOX_BORDER = 0.10
"""Width (m) of the sandbox map's border left out of the interior measure (the box's walls and the floor that
the camera's region of interest catches)."""


# ---- measurement ---------------------------------------------------------------------------------------------
def flank_slope(h: np.ndarray, apex: tuple[int, int], step: tuple[int, int], cell_size: float,
                band: tuple[float, float] = FLANK_BAND) -> tuple[float, int]:
    """Slope (deg) of one flank of a mound: the profile from ``apex`` (row, col) in the direction ``step``
    ((di, dj), each -1, 0 or 1) to the grid's edge, with distance k |step| ``cell_size`` from the apex; the
    points whose height above the profile's lowest point lies within ``band`` (fractions) of the apex's are
    fitted by least squares h = a + b d; the slope is atan(-b). Returns (slope in degrees, points fitted);
    (nan, n) where fewer than 3 points lie in the band."""
    h = np.asarray(h, dtype=np.float64)
    i, j = apex
    di, dj = step
    n = h.shape[0] * h.shape[1]
    k = np.arange(n)
    rows, cols = i + di * k, j + dj * k
    inside = (rows >= 0) & (rows < h.shape[0]) & (cols >= 0) & (cols < h.shape[1])
    k = k[inside]
    profile = h[rows[inside], cols[inside]]
    base = profile.min()
    top = profile[0] - base
    rel = profile - base
    fit = (rel > band[0] * top) & (rel < band[1] * top)
    if fit.sum() < 3 or top <= 0:
        return float("nan"), int(fit.sum())
    d = k[fit] * math.hypot(di, dj) * cell_size
    b = np.polyfit(d, profile[fit], 1)[0]
    return math.degrees(math.atan(-b)), int(fit.sum())


def cone_slopes(h: np.ndarray, cell_size: float, apex: tuple[int, int] | None = None) -> dict:
    """Flank slopes of a mound along the four axis directions and the four diagonals from its apex (the highest
    cell when None): mean, min and max in degrees, and the fewest points any fit used."""
    h = np.asarray(h, dtype=np.float64)
    if apex is None:
        apex = tuple(int(v) for v in np.unravel_index(np.argmax(h), h.shape))
    out = {"apex": list(apex)}
    for name, steps in (("axis", ((0, 1), (0, -1), (1, 0), (-1, 0))),
                        ("diagonal", ((1, 1), (1, -1), (-1, 1), (-1, -1)))):
        fits = [flank_slope(h, apex, s, cell_size) for s in steps]
        slopes = [f[0] for f in fits]
        out[name] = {"mean": float(np.mean(slopes)), "min": float(np.min(slopes)), "max": float(np.max(slopes)),
                     "points": int(min(f[1] for f in fits))}
    return out


def slope_tolerance(repose_deg: float, points: int) -> float:
    """Tolerance (deg) of a flank slope fitted over ``points`` cells: the fitted run's two ends (where the
    rounded apex and the toe begin) are each resolved to about half a cell, so its rise is known to one cell's
    rise, tan(theta) dx, over a run of (points - 1) dx: tan is known to tan(theta) / (points - 1)."""
    t = math.tan(math.radians(repose_deg))
    return math.degrees(math.atan(t * (1 + 1 / max(points - 1, 1)))) - repose_deg


# ---- helpers -------------------------------------------------------------------------------------------------
def _check(name, backend, reference, measured, unit, tolerance, note="", applies=True, error=None) -> dict:
    """One check; ``error`` = measured - reference unless given; pass = |error| <= tolerance where it applies."""
    measured = None if measured is None else float(measured)
    reference = None if reference is None else float(reference)
    if error is None and measured is not None and reference is not None:
        error = measured - reference
    ok = None
    if applies and error is not None:
        ok = bool(math.isfinite(error) and abs(error) <= tolerance)
    return {"name": name, "backend": backend, "reference": reference, "measured": measured,
            "error": None if error is None else float(error), "unit": unit,
            "tolerance": None if tolerance is None else float(tolerance), "pass": ok, "note": note}


def _sim(config: SimConfig, backend: str, arch: str):
    return SoilSim(config, backend=backend, arch=arch if backend == "taichi" else "auto")


def _cone_height(volume: float, repose_deg: float) -> float:
    """Height of a cone of ``volume`` at the repose angle: V = pi h^3 / (3 tan^2 theta)."""
    t = math.tan(math.radians(repose_deg))
    return (3 * volume * t * t / math.pi) ** (1 / 3)


def _slope_checks(prefix: str, backend: str, cfg: SimConfig, h: np.ndarray, moved: int, what: str) -> list[dict]:
    repose = cfg.repose_angle_deg
    if backend == "light":
        return [_check(f"{prefix} ({d})", backend, repose, None, "deg", None, applies=False,
                       note="n/a: the light backend has no slippage (settle returns 0), the " + what
                            + " keeps its deposited shape") for d in ("axis", "diagonal")]
    s = cone_slopes(h, cfg.cell_size)
    checks = []
    for d in ("axis", "diagonal"):
        m = s[d]
        tol = slope_tolerance(repose, m["points"])
        checks.append(_check(
            f"{prefix} ({d})", backend, repose, m["mean"], "deg", tol,
            note=f"mean of 4 {d} flanks from the apex {s['apex']}, range {m['min']:.2f}-{m['max']:.2f} deg, "
                 f">= {m['points']} cells fitted between {FLANK_BAND[0]:.0%} and {FLANK_BAND[1]:.0%} of the apex "
                 f"height; {moved} sweeps moved soil"))
    return checks


# ---- the scenarios -------------------------------------------------------------------------------------------
def _column(cfg: SimConfig, backend: str, arch: str) -> list[dict]:
    """Check 1: a 5 x 5 cell column whose volume makes a cone of CONE_RADIUS_CELLS, settled."""
    r, dx = CONE_RADIUS_CELLS, cfg.cell_size
    n = 2 * r + 15
    c = n // 2
    t = math.tan(cfg.repose_angle)
    height = math.pi * (r * dx) ** 3 * t / 3 / (25 * dx * dx)
    site = cfg.with_(shape=(n, n))
    sim = _sim(site, backend, arch)
    h = np.zeros(site.shape)
    h[c - 2:c + 3, c - 2:c + 3] = height
    sim.set_heights(h)
    moved = sim.settle(max_sweeps=20_000)
    return _slope_checks("repose angle of a settled column", backend, site, sim.heights()[0], moved,
                         f"{height:.3g} m column")


def _pile(cfg: SimConfig, backend: str, arch: str) -> list[dict]:
    """Check 4: a Gaussian pile of one cell's sigma holding a cone of CONE_RADIUS_CELLS, settled."""
    r, dx = CONE_RADIUS_CELLS, cfg.cell_size
    n = 2 * r + 15
    centre = (n // 2 + 0.5) * dx
    t = math.tan(cfg.repose_angle)
    volume = math.pi * (r * dx) ** 3 * t / 3
    site = cfg.with_(shape=(n, n))
    sim = _sim(site, backend, arch)
    added = float(sim.deposit_piles([[centre, centre]], np.eye(2) * dx**2, [volume])[0])
    moved = sim.settle(max_sweeps=20_000)
    h = sim.heights()[0]
    checks = _slope_checks("dumped pile flank slope", backend, site, h, moved, "pile")
    ref = _cone_height(added, cfg.repose_angle_deg)
    if backend == "light":
        checks.append(_check("dumped pile height (V = pi h^3 / (3 tan^2 theta))", backend, ref, h.max(), "m", None,
                             applies=False, note="n/a: no slippage in the light backend; measured is the "
                                                 "unsettled Gaussian's peak"))
    else:
        # The apex is a flat-topped cell, so its height is known to about one cell's rise tan(theta) dx.
        checks.append(_check(
            "dumped pile height (V = pi h^3 / (3 tan^2 theta))", backend, ref, h.max(), "m", t * dx,
            note=f"V = {added:.4g} m^3 deposited with sigma = 1 cell; tolerance one cell's rise tan(theta) dx; "
                 f"relative error {(h.max() - ref) / ref:+.1%}"))
    return checks


def _push(cfg: SimConfig, backend: str, arch: str) -> list[dict]:
    """Checks 2 and 3: the blade pushes through a long uniform layer, far past its capacity, in legs of one
    blade width; the load ahead of the blade is measured after each leg, the windrows at the end."""
    m, dx = cfg.machine, cfg.cell_size
    w, hb = m.blade.width, m.blade.height
    layer = 0.18 * hb  # 0.15 m under the small dozer's 0.84 m blade
    legs = 9
    leg = 0.41 * w  # 1 m for the small dozer: 9 legs, 3.7 blade widths
    x0 = 0.3 * w / 2.44 + 2 * dx
    nrow = math.ceil(2.6 * w / dx)
    ncol = math.ceil((x0 + legs * leg + m.blade_offset + cfg.load_length + 0.5 * w) / dx)
    site = cfg.with_(shape=(nrow, ncol), settle_sweeps_after_leg=0)
    sim = _sim(site, backend, arch)
    sim.set_heights(np.full(site.shape, layer))
    yc = (nrow // 2) * dx
    ic = round(yc / dx)  # cell rows ic - e ... ic + e - 1 are the blade's swept width
    e = round(w / 2 / dx)
    half = site.load_half_width
    rows = slice(ic - round(half / dx), ic + round(half / dx))
    cap = m.blade.j1265_capacity
    before = int(sim.total_quanta()[0])
    x, spilled, loads = x0, 0.0, []
    for _ in range(legs):
        res = sim.drive([x, yc, 0.0], [x + leg, yc, 0.0])
        x += leg
        spilled += float(res.spilled_volume[0])
        h = sim.heights()[0]
        edge = math.floor((x + m.blade_offset) / dx)
        loads.append(float(np.clip(h[rows, edge - 1:] - layer, 0, None).sum() * dx * dx))
    exact = int(sim.total_quanta()[0]) == before
    h = sim.heights()[0]
    steady = float(np.mean(loads[-3:])) if backend != "light" else loads[-1]
    spread = float(np.max(loads[-3:]) - np.min(loads[-3:]))
    nominal = layer * w * legs * leg  # the layer over the swept width along the edge's path
    removed = float(np.clip(layer - h, 0, None).sum() * dx * dx)  # what the blade took out below the layer
    curve = ", ".join(f"{v / cap:.2f}" for v in loads)
    checks = []
    if backend == "light":
        checks.append(_check("blade load at capacity / SAE J1265", backend, 1.0, steady / cap, "x J1265", None,
                             applies=False,
                             note=f"n/a: the light backend has no capacity limit, its load (after the last leg) is "
                                  f"all the soil cut ({removed / cap:.2f} x J1265); load after each leg: {curve}"))
    else:
        # J1265 is a rating of real blades; the load's footprint is resolved to a cell at each blade end (2 dx / W)
        # and at its toe; the steady state still wobbles by `spread`. 15 % covers these with a margin.
        checks.append(_check(
            "blade load at capacity / SAE J1265", backend, 1.0, steady / cap, "x J1265", 0.15,
            note=f"J1265 = 0.8 W H^2 = {cap:.4g} m^3; steady load = mean of the last 3 of {legs} legs of "
                 f"{leg:.3g} m through a {layer:.3g} m layer (load after each leg: {curve} x J1265; last-3 spread "
                 f"{spread / cap:.3f}); soil taken out below the layer {removed / cap:.2f} x J1265 (nominal "
                 f"{nominal / cap:.2f}); mass exact: {exact}"))
        checks.append(_check(
            "above capacity: spilled / (removed - load)", backend, None, spilled / max(removed - steady, 1e-12),
            "fraction", None, applies=False,
            note=f"what the model does above capacity: of the {removed - steady:.4g} m^3 taken out but not in the "
                 f"load, {spilled:.4g} m^3 left the blade as particles (thrown sideways at the load's ends, or over "
                 f"the blade's top); where it came to rest: the windrow checks below"))
    # Windrows: soil above the layer beside the swept width, along the path the blade's edge has passed.
    j0 = math.ceil((x0 + m.blade_offset) / dx)
    j1 = math.floor((x + m.blade_offset) / dx) - 1
    cells = h[:, j0:j1] - layer
    sides = {}
    for name, band in (("left (-y)", np.arange(ic - e - 1, -1, -1)), ("right (+y)", np.arange(ic + e, nrow))):
        part = np.clip(cells[band], 0, None)
        dist = (np.abs(band + 0.5 - ic) * dx - w / 2)  # m past the blade's end, cell centres
        vol = float(part.sum() * dx * dx)
        centroid = float((part.sum(axis=1) * dist).sum() / max(part.sum(), 1e-30))
        crest = float(np.median(dist[np.argmax(part, axis=0)]))
        sides[name] = (vol, centroid, crest, float(np.median(part.max(axis=0))))
    strip = float(np.clip(cells[ic - e:ic + e], 0, None).sum() * dx * dx)
    side_vol = sum(s[0] for s in sides.values())
    flank = half - w / 2
    share = side_vol / max(removed - steady, 1e-30)
    for name, (vol, centroid, crest, rise) in sides.items():
        if backend == "light":
            checks.append(_check(f"windrow {name}: crest past the blade end", backend, flank / 2, crest, "m", None,
                                 applies=False, note=f"n/a: the light backend spills nothing sideways; "
                                                     f"{vol:.3g} m^3 beside the path"))
            continue
        # The model throws the spill from the load's outer cells, which reach from the blade end out to
        # load_flank * H_b / tan(theta) past it: the crest should lie in that band. Reference = its middle,
        # tolerance = half the band and a cell (the crest is resolved to a cell).
        checks.append(_check(
            f"windrow {name}: crest past the blade end", backend, flank / 2, crest, "m", flank / 2 + dx,
            note=f"{vol:.4g} m^3 above the layer beside the path ({vol / cap:.2f} x J1265), centroid "
                 f"{centroid:.3g} m and median crest {crest:.3g} m past the blade end, crest {rise:.3g} m above "
                 f"the layer; reference: the middle of the load's flank [0, load_flank H_b / tan(theta)] = "
                 f"[0, {flank:.3g}] m past the blade end"))
    if backend != "light":
        left, right = (s[0] for s in sides.values())
        checks.append(_check(
            "windrows: left / right volume (symmetry)", backend, 1.0, left / max(right, 1e-30), "ratio", 0.1,
            note=f"a straight push along the grid's axis is symmetric; 10 % allows the one-cell offset of the blade "
                 f"on the grid; beside the path {side_vol:.4g} m^3 ({share:.0%} of the soil taken out and not in "
                 f"the load), left in the swept strip {strip:.4g} m^3 (over the blade's top and the load's "
                 f"slumps), load {steady:.4g} m^3, taken out {removed:.4g} m^3"))
    return checks


def _sandbox(cfg: SimConfig, backend: str, arch: str, shared: Path | None) -> list[dict]:
    """Check 5: the real Kinect pile, settled: how much moves."""
    name = "real sandbox pile stability: moved / total"
    path = None if shared is None else Path(shared) / SANDBOX_PILE
    if path is None or not path.is_file():
        return [_check(name, backend, 0.0, None, "fraction", None, applies=False,
                       note=f"skipped: {'no shared folder given' if shared is None else f'{path} not found'}")]
    from ..hardware.perception import sandbox_height_map  # the hardware package loads cv2: only this check needs it

    cell = 0.01
    hmap = sandbox_height_map(np.load(path), cell_size=cell)
    site = SimConfig(shape=hmap.shape, cell_size=cell, repose_angle_deg=cfg.repose_angle_deg, quantum=cfg.quantum)
    sim = _sim(site, backend, arch)
    sim.set_heights(hmap)
    h0 = sim.heights()[0]
    sweeps = sim.settle(max_sweeps=10_000)
    h1 = sim.heights()[0]
    dh = np.abs(h1 - h0)
    b = round(SANDBOX_BORDER / cell)
    inner = (slice(b, -b), slice(b, -b))
    whole = float(0.5 * dh.sum() / h0.sum())
    interior = float(0.5 * dh[inner].sum() / h0[inner].sum())
    # Depth noise: the residual of each interior cell against the mean of its 8 neighbours.
    pad = np.pad(h0, 1, mode="edge")
    mean8 = (sum(pad[1 + a:pad.shape[0] - 1 + a, 1 + c:pad.shape[1] - 1 + c]
                 for a in (-1, 0, 1) for c in (-1, 0, 1)) - h0) / 8
    noise = float(np.std((h0 - mean8)[inner]) * math.sqrt(8 / 9))
    mean_height = float(h0[inner].mean())
    tol = noise / mean_height
    steep = float(np.mean(np.degrees(np.arctan(np.hypot(*np.gradient(h0, cell))))[inner] > cfg.repose_angle_deg))
    base = (f"{hmap.shape[0]} x {hmap.shape[1]} cells of {cell} m from {path.name}; interior = more than "
            f"{SANDBOX_BORDER} m in from the map's edge (box walls, floor); whole map moved {whole:.4f}, max height "
            f"change {dh.max() * 1000:.1f} mm (interior {dh[inner].max() * 1000:.1f} mm); {steep:.1%} of interior "
            f"cells steeper than the repose angle before settling (central differences); depth noise "
            f"{noise * 1000:.2f} mm, mean interior height {mean_height * 1000:.1f} mm")
    if backend == "light":
        return [_check(name + " (interior)", backend, 0.0, interior, "fraction", None, applies=False,
                       note="n/a: the light backend has no slippage, nothing moves; " + base)]
    return [_check(name + " (interior)", backend, 0.0, interior, "fraction", tol,
                   note=f"{sweeps} sweeps moved soil; tolerance = noise / mean height: what moving every cell by "
                        f"the depth noise would move; " + base)]


# ---- the report ----------------------------------------------------------------------------------------------
def physics_report(arch: str = "auto", shared: Path | None = None, backends=("taichi", "light"), *,
                   config: SimConfig | None = None) -> dict:
    """Run the physical validation suite in ``backends`` and return ``{"config": ..., "checks": [...]}``.

    ``arch``: where the Taichi kernels run; ``shared``: the shared folder holding ``data/real_sandbox`` (the
    sandbox check is skipped, with a reason, when it is None or the file is absent); ``config``: the soil and
    machine (default ``SimConfig.small_dozer()``). Deterministic: the same call gives the same report."""
    cfg = SimConfig.small_dozer() if config is None else config
    if not isinstance(cfg, SimConfig):
        raise ValueError(f"config must be a SimConfig or None, got {type(cfg).__name__}")
    backends = tuple(backends)
    for b in backends:
        if b not in BACKENDS:
            raise ValueError(f"backends must be drawn from {BACKENDS}, got {b!r}")
    checks = []
    for b in backends:
        checks += _column(cfg, b, arch)
        checks += _push(cfg, b, arch)
        checks += _pile(cfg, b, arch)
        checks += _sandbox(cfg, b, arch, shared)
    m = cfg.machine
    return {
        "config": {"repose_angle_deg": cfg.repose_angle_deg, "cell_size": cfg.cell_size, "quantum": cfg.quantum,
                   "blade_width": m.blade.width, "blade_height": m.blade.height,
                   "j1265_capacity": m.blade.j1265_capacity, "load_flank": cfg.load_flank,
                   "particle_friction": cfg.friction, "slip_sweeps_per_substep": cfg.slip_sweeps_per_substep},
        "backends": list(backends),
        "checks": checks,
    }


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:.4g}"


def physics_json(report: dict) -> str:
    """``report`` as strict JSON text: numpy values as Python ones, a value that is not finite (a fit with too few
    points) as null."""
    def plain(value):
        if isinstance(value, dict):
            return {str(k): plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, float) and not math.isfinite(value):
            return None
        return value

    return json.dumps(plain(report), indent=2, ensure_ascii=False, allow_nan=False) + "\n"


def physics_markdown(report: dict) -> str:
    """The report as Markdown: the configuration, a table of the checks, and their notes."""
    c = report["config"]
    lines = ["# Physical validation", "",
             (f"Repose angle {c['repose_angle_deg']} deg, cells {c['cell_size']} m, blade {c['blade_width']} m x "
             f"{c['blade_height']} m (J1265 capacity {c['j1265_capacity']:.4g} m^3), particle friction "
             f"{c['particle_friction']:.4g}."), "",
             "| # | check | backend | reference | measured | error | tolerance | unit | pass |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for k, ch in enumerate(report["checks"], 1):
        ok = {True: "yes", False: "**no**", None: "n/a"}[ch["pass"]]
        lines.append(f"| {k} | {ch['name']} | {ch['backend']} | {_fmt(ch['reference'])} | {_fmt(ch['measured'])} | "
                     f"{_fmt(ch['error'])} | {_fmt(ch['tolerance'])} | {ch['unit']} | {ok} |")
    lines += ["", "Notes:", ""]
    lines += [f"- [{k}] {ch['note']}" for k, ch in enumerate(report["checks"], 1) if ch["note"]]
    return "\n".join(lines) + "\n"


SWEEP = {"repose_angle_deg": (28.0, 32.0, 36.0), "particle_friction": (0.8, 1.0, 1.25),
         "blade_capacity": (0.8, 1.0, 1.25)}
"""Default one-at-a-time sweep: the repose angle in degrees; particle friction and blade capacity as factors of
their defaults (friction x tan(repose); capacity by scaling the blade's height by sqrt(factor), as J1265's
0.8 W H^2 goes with H^2)."""


def _swept_sim(sim: SimConfig, parameter: str, value: float) -> SimConfig:
    if parameter == "repose_angle_deg":
        return sim.with_(repose_angle_deg=float(value))
    if parameter == "particle_friction":
        return sim.with_(particle_friction=float(value) * sim.friction)
    if parameter == "blade_capacity":
        m = sim.machine
        blade = replace(m.blade, height=m.blade.height * math.sqrt(float(value)))
        return sim.with_(machine=replace(m, blade=blade))
    raise ValueError(f"parameter must be one of {tuple(SWEEP)}, got {parameter!r}")


def sensitivity_sweep(episodes: int = 2, scenario: str = "init", seed: int = 0, arch: str = "auto",
                      backend: str = "taichi", config=None, sweep: dict | None = None) -> dict:
    """SnP's metrics (``rollout.run_episodes("snp", ...)``, ``episodes`` seeded episodes on ``scenario``) while
    one soil parameter at a time takes the values of ``sweep`` (default ``SWEEP``) and the others keep their
    defaults (``config``: an ``EnvConfig``, default ``EnvConfig()``). Returns ``{"rows": [...]}``, one row per
    (parameter, value) with the mean metrics over the episodes and the setting's actual value."""
    base = EnvConfig() if config is None else config
    sweep = SWEEP if sweep is None else sweep
    rows = []
    for parameter, values in sweep.items():
        for value in values:
            sim = _swept_sim(base.sim, parameter, value)
            eps = run_episodes("snp", scenario, episodes, seed=seed, config=replace(base, sim=sim), backend=backend,
                               arch=arch)
            metrics = {k: float(np.mean([e.metrics()[k] for e in eps])) for k in eps[0].metrics()}
            rows.append({"parameter": parameter, "value": float(value),
                         "repose_angle_deg": sim.repose_angle_deg, "particle_friction": sim.friction,
                         "j1265_capacity": sim.machine.blade.j1265_capacity, **metrics})
    return {"policy": "snp", "scenario": scenario, "episodes": episodes, "seed": seed, "backend": backend,
            "rows": rows}


def sensitivity_markdown(sweep: dict) -> str:
    """The sweep as a Markdown table."""
    lines = [(f"SnP on `{sweep['scenario']}`, {sweep['episodes']} episodes (seeds {sweep['seed']}..), "
             f"{sweep['backend']} backend; means over the episodes."), "",
             ("| parameter | value | repose (deg) | friction | J1265 (m^3) | volume left (m^3) | height left (m) | "
             "time (s) | reward | done rate |"), "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in sweep["rows"]:
        lines.append(f"| {r['parameter']} | {r['value']:g} | {r['repose_angle_deg']:g} | {r['particle_friction']:.3f} "
                     f"| {r['j1265_capacity']:.3f} | {r['volume']:.4f} | {r['height']:.4f} | {r['time']:.1f} | "
                     f"{r['reward']:.3f} | {r['done_rate']:.2f} |")
    return "\n".join(lines) + "\n"
