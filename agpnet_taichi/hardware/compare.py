"""Simulation against reality: replay a session in the soil simulator and compare the height maps step by step
(the paper's Fig. 1 puts simulated and real height maps side by side).

For each backend, a ``SoilSim`` starts from the session's first measured height map (``SoilSim.set_heights``)
with the session's target grade (``set_target``: the blade never cuts below it), then runs each later step's
legs (``SoilSim.drive``). A step recorded with an action but no legs gets its six legs from the planner
(``observation.pixel_centres`` and ``six_legs.plan_action``, as ``GradingEnv`` does) from the last pose measured
before it, turning at the end to the yaw of the session's first pose; an action whose points fall outside the
site is not run (a failed action). After every step that has a measured map (the last one of that step), the
simulated map, cast to float32 like the measured ones, is compared with it.

Metrics, with d = sim - real over the H x W cells and dx the cell size:

- ``rmse`` sqrt(mean d^2), ``mae`` mean |d|, ``bias`` mean d (> 0: the simulator leaves more soil), ``p95`` the
  95th percentile of |d| (``numpy.percentile``, linear interpolation), all in m;
- ``volume_diff`` (m^3): the volume above the target, sum max(h - target, 0) dx^2, simulated less measured;
  ``total_volume_diff`` (m^3) sum(d) dx^2;
- ``iou``: the graded cells, |h - target| <= tolerance (the config's ``reward.grade_tolerance``, 0.01 m for a
  bare ``SimConfig``), in both maps over those in either; 1 when neither map has a graded cell;
- ``chamfer`` (m): the two surfaces as point clouds, one point (x, y, h) per cell centre, and the symmetric mean
  nearest-neighbour distance 0.5 (mean_a min_b |a - b| + mean_b min_a |a - b|), exact, with
  ``scipy.spatial.cKDTree``.

The target: the session's ``target`` map where it has one, else the first map's base level, its 5th percentile
of heights (a scalar), taken as flat ground. ``overall`` holds the mean of each metric over the compared steps.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..env import EnvConfig
from ..env.six_legs import plan_action
from ..io import agg_figure, atomic_write
from ..sim import BACKENDS, SoilSim
from ..sim.observation import pixel_centres
from .session import Session, load_session

METRICS = ("rmse", "mae", "bias", "p95", "volume_diff", "total_volume_diff", "iou", "chamfer")
BASE_PERCENTILE = 5.0
"""The base level of a session without a target: this percentile of the first map's heights."""
DEFAULT_TOLERANCE = 0.01


# --------------------------------------------------------------------------------------------------------------
# Metrics


def _pair(sim, real) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(sim, np.float64), np.asarray(real, np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.size == 0:
        raise ValueError(f"sim and real must be non-empty 2-D maps of one shape, got {a.shape} and {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("sim and real must be finite")
    return a, b


def rmse(sim, real) -> float:
    a, b = _pair(sim, real)
    return float(np.sqrt(np.mean((a - b) ** 2)))


def mae(sim, real) -> float:
    a, b = _pair(sim, real)
    return float(np.mean(np.abs(a - b)))


def bias(sim, real) -> float:
    """Mean of sim - real: positive where the simulator leaves more soil than was measured."""
    a, b = _pair(sim, real)
    return float(np.mean(a - b))


def p95(sim, real) -> float:
    a, b = _pair(sim, real)
    return float(np.percentile(np.abs(a - b), 95))


def volume_above(h, target, cell_size: float) -> float:
    h = np.asarray(h, np.float64)
    return float(np.maximum(h - np.broadcast_to(target, h.shape), 0).sum() * cell_size**2)


def graded(h, target, tolerance: float) -> np.ndarray:
    h = np.asarray(h, np.float64)
    return np.abs(h - np.broadcast_to(target, h.shape)) <= tolerance


def graded_iou(sim, real, target, tolerance: float) -> float:
    """Cells within ``tolerance`` of ``target`` in both maps over those in either (1 when in neither)."""
    a, b = _pair(sim, real)
    ga, gb = graded(a, target, tolerance), graded(b, target, tolerance)
    union = int(np.count_nonzero(ga | gb))
    return 1.0 if union == 0 else float(np.count_nonzero(ga & gb) / union)


def surface_points(h, cell_size: float) -> np.ndarray:
    """(H W, 3) points (x, y, h) at the cell centres, ((j + 0.5) dx, (i + 0.5) dx)."""
    h = np.asarray(h, np.float64)
    i, j = np.mgrid[0:h.shape[0], 0:h.shape[1]]
    return np.column_stack([(j.ravel() + 0.5) * cell_size, (i.ravel() + 0.5) * cell_size, h.ravel()])


def chamfer(sim, real, cell_size: float) -> float:
    """Symmetric mean nearest-neighbour distance (m) between the surfaces' cell-centre point clouds."""
    a, b = _pair(sim, real)
    pa, pb = surface_points(a, cell_size), surface_points(b, cell_size)
    da, _ = cKDTree(pb).query(pa, k=1)
    db, _ = cKDTree(pa).query(pb, k=1)
    return float(0.5 * (da.mean() + db.mean()))


def map_metrics(sim, real, target, cell_size: float, tolerance: float) -> dict[str, float]:
    """Every metric of ``METRICS`` for one pair of maps."""
    a, b = _pair(sim, real)
    d = a - b
    return {"rmse": float(np.sqrt(np.mean(d**2))), "mae": float(np.mean(np.abs(d))), "bias": float(np.mean(d)),
            "p95": float(np.percentile(np.abs(d), 95)),
            "volume_diff": volume_above(a, target, cell_size) - volume_above(b, target, cell_size),
            "total_volume_diff": float(d.sum() * cell_size**2),
            "iou": graded_iou(a, b, target, tolerance), "chamfer": chamfer(a, b, cell_size)}


# --------------------------------------------------------------------------------------------------------------
# Replay


@dataclass
class BackendComparison:
    backend: str
    steps: list[int]
    """The steps compared: how many steps had ended when each compared map was measured."""
    metrics: list[dict[str, float]]
    overall: dict[str, float]
    maps: np.ndarray = field(repr=False)
    """(len(steps), H, W) float32: the simulated maps compared."""


@dataclass
class Comparison:
    session: str | None
    target: str
    """"session" (the session's target map) or "base level" (the first map's 5th percentile)."""
    tolerance: float
    backends: dict[str, BackendComparison]
    real: np.ndarray = field(repr=False)
    """(len(steps), H, W) float32: the measured maps compared, in the same order."""
    initial: np.ndarray = field(repr=False)
    """The first measured map, the replay's initial state."""
    start_step: int = 0
    cell_size: float = 1.0

    @property
    def steps(self) -> list[int]:
        return next(iter(self.backends.values())).steps

    def to_dict(self) -> dict:
        return {"session": self.session, "target": self.target, "tolerance": self.tolerance,
                "start_step": self.start_step, "metrics": list(METRICS),
                "cell_size": self.cell_size,
                "backends": {name: {"steps": b.steps, "per_step": b.metrics,
                                    "overall": {k: None if math.isnan(v) else v for k, v in b.overall.items()}}
                             for name, b in self.backends.items()}}


def _target(session: Session) -> tuple[np.ndarray, str]:
    if session.target is not None:
        return session.target.astype(np.float64), "session"
    level = float(np.percentile(session.maps[0].astype(np.float64), BASE_PERCENTILE))
    return np.full(session.sim_config.shape, level), "base level"


def _step_legs(session: Session, step: int, face_yaw: float) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    legs = session.legs(step)
    action = session.actions[step]
    if legs or action[0] < 0:
        return legs
    before = np.flatnonzero(session.pose_after <= step)
    if before.size == 0:
        raise ValueError(f"{session.path}: step {step} has an action but no legs and no pose measured before it to "
                         "plan them from")
    pose = session.poses[before[-1]][None]
    config: EnvConfig = session.config
    points = pixel_centres(pose, action[None], config.observation, config.sim.cell_size)[0]  # (2, 2): p, s
    width, height = config.sim.extent
    if np.any(points[:, 0] < 0) or np.any(points[:, 0] > width) or np.any(points[:, 1] < 0) \
            or np.any(points[:, 1] > height):
        return []  # a failed action: not run
    planned = plan_action(pose, points[None, 0], points[None, 1], np.array([face_yaw]))
    return [(leg.start[0], leg.end[0], leg.blade_down) for leg in planned]


def replay(session: Session, backend: str, arch: str = "cpu") -> tuple[list[int], np.ndarray]:
    """The steps with a measured map after the first one, and the simulated maps (float32) after them."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    sim = SoilSim(session.sim_config, num_envs=1, backend=backend, arch=arch)
    target, _ = _target(session)
    sim.set_heights(session.maps[0].astype(np.float64))
    sim.set_target(target)
    start = int(session.map_after[0])
    face_yaw = float(session.poses[0, 2]) if len(session.poses) else 0.0
    compared = sorted({int(k) for k in session.map_after[1:] if k > start})
    steps, maps = [], []
    for step in range(start, session.steps):
        for k, (a, b, down) in enumerate(_step_legs(session, step, face_yaw)):
            try:
                sim.drive(a, b, down)
            except ValueError as err:
                raise ValueError(f"{session.path}: step {step}, leg {k}: {err}") from err
        if step + 1 in compared:
            steps.append(step + 1)
            maps.append(sim.heights()[0].astype(np.float32))
    shape = session.sim_config.shape
    return steps, np.stack(maps) if maps else np.zeros((0, *shape), np.float32)


def compare_session(session, backends=("taichi", "light"), arch: str = "cpu") -> Comparison:
    """Replay ``session`` (a ``Session`` or a path for ``load_session``) on each backend and compare the maps
    after every step with the measured ones; see the module docstring for the metrics."""
    if not isinstance(session, Session):
        session = load_session(session)
    backends = (backends,) if isinstance(backends, str) else tuple(backends)
    if not backends or any(b not in BACKENDS for b in backends) or len(set(backends)) != len(backends):
        raise ValueError(f"backends must be distinct names from {BACKENDS}, got {backends!r}")
    config = session.config
    tolerance = config.reward.grade_tolerance if isinstance(config, EnvConfig) else DEFAULT_TOLERANCE
    target, target_kind = _target(session)
    dx = session.sim_config.cell_size
    last = {int(k): i for i, k in enumerate(session.map_after)}  # the last map of each step
    out, real = {}, None
    for name in backends:
        steps, maps = replay(session, name, arch)
        if real is None:
            real = np.stack([session.maps[last[k]] for k in steps]) if steps else maps[:0]
        metrics = [map_metrics(m, r, target, dx, tolerance) for m, r in zip(maps, real)]
        overall = {k: float(np.mean([m[k] for m in metrics])) if metrics else math.nan for k in METRICS}
        out[name] = BackendComparison(name, steps, metrics, overall, maps)
    return Comparison(None if session.path is None else str(session.path), target_kind, float(tolerance), out,
                      real, session.maps[0], int(session.map_after[0]), float(dx))


# --------------------------------------------------------------------------------------------------------------
# Reports


def to_markdown(comparison: Comparison) -> str:
    """One Markdown table per backend: a row per compared step and the overall mean."""
    units = {"rmse": "mm", "mae": "mm", "bias": "mm", "p95": "mm", "volume_diff": "L", "total_volume_diff": "L",
             "iou": "", "chamfer": "mm"}
    scale = {"mm": 1e3, "L": 1e3, "": 1.0}
    head = ["step"] + [f"{k} ({units[k]})" if units[k] else k for k in METRICS]
    blocks = []
    for name, b in comparison.backends.items():
        lines = [f"### {name} (target: {comparison.target})", "", "| " + " | ".join(head) + " |",
                 "|" + "---|" * len(head)]
        rows = [(str(s), m) for s, m in zip(b.steps, b.metrics)] + [("overall", b.overall)]
        for label, m in rows:
            cells = [f"{m[k] * scale[units[k]]:.3f}" for k in METRICS]
            cells = ["0.000" if c == "-0.000" else c for c in cells]
            lines.append("| " + " | ".join([label] + cells) + " |")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def write_json(comparison: Comparison, path) -> Path:
    text = json.dumps(comparison.to_dict(), indent=2, allow_nan=False)
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text + "\n", encoding="utf-8"))


def _selected(n: int, rows: int) -> list[int]:
    if n <= rows:
        return list(range(n))
    return sorted({round(v) for v in np.linspace(0, n - 1, rows)})


def comparison_figure(comparison: Comparison, path: str | os.PathLike, rows: int = 4, *,
                      dpi: float = 80) -> Path:
    """Fig. 1 style: a row per selected step (up to ``rows``, evenly spread, the last included); columns the
    measured map, the simulated map of each backend (one height scale) and sim - real of each backend (one
    symmetric scale). Written atomically as PNG (or by the suffix: .png, .pdf, .svg)."""
    path = Path(path)
    fmt = path.suffix.lower()[1:]
    if fmt not in ("png", "pdf", "svg"):
        raise ValueError(f"path must end in .png, .pdf or .svg, got {str(path)!r}")
    if not (isinstance(rows, int) and rows >= 1):
        raise ValueError(f"rows must be an integer >= 1, got {rows!r}")
    names = list(comparison.backends)
    steps = comparison.steps
    picks = _selected(len(steps), rows)
    real = comparison.real
    if not picks:  # nothing after the first map: show it alone
        picks, real, sims = [0], comparison.initial[None], {n: comparison.initial[None] for n in names}
        labels = [comparison.start_step]
    else:
        sims, labels = {n: comparison.backends[n].maps for n in names}, [steps[i] for i in picks]
    hmaps = [real[picks]] + [sims[n][picks] for n in names]
    lo = min(float(np.min(m)) for m in hmaps)
    hi = max(max(float(np.max(m)) for m in hmaps), lo + 1e-6)
    diffs = [sims[n][picks].astype(np.float64) - real[picks] for n in names]
    lim = max(max(float(np.abs(d).max()) for d in diffs), 1e-6)
    rows_h, cols_w = real.shape[1:]
    ncols = 1 + 2 * len(names)
    panel = 2.6
    fig = agg_figure((panel * ncols, panel * rows_h / cols_w * len(picks) + 1.0), dpi)
    axes = fig.subplots(len(picks), ncols, squeeze=False)
    extent = (0, cols_w * comparison.cell_size, 0, rows_h * comparison.cell_size)
    for r, (i, step) in enumerate(zip(picks, labels)):
        panels = [("real", real[i], "viridis", lo, hi)]
        panels += [(f"sim {n}", sims[n][i], "viridis", lo, hi) for n in names]
        panels += [(f"{n} - real", d[r], "RdBu_r", -lim, lim) for n, d in zip(names, diffs)]
        for c, (title, img, cmap, vmin, vmax) in enumerate(panels):
            ax = axes[r, c]
            im = ax.imshow(img, origin="lower", extent=extent, cmap=cmap, vmin=vmin, vmax=vmax,
                           interpolation="nearest")
            ax.set_title(f"{title}, step {step}", fontsize="small")
            ax.tick_params(labelsize="x-small")
            if r == len(picks) - 1:
                fig.colorbar(im, ax=axes[:, c], location="bottom", shrink=0.8,
                             label="height (m)" if c <= len(names) else "difference (m)")
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format=fmt, dpi=dpi))


def write_report(comparison: Comparison, out_dir) -> tuple[Path, Path]:
    """``out_dir/compare.json`` and ``out_dir/compare.png``."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out must be a folder (or not exist yet), got the file {out}")
    return write_json(comparison, out / "compare.json"), comparison_figure(comparison, out / "compare.png")


__all__ = ["METRICS", "BackendComparison", "Comparison", "bias", "chamfer", "compare_session", "comparison_figure",
           "graded_iou", "mae", "map_metrics", "p95", "replay", "rmse", "surface_points", "to_markdown",
           "volume_above", "write_json", "write_report"]
