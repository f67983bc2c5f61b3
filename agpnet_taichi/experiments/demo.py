"""The two demos of the command line.

- ``agpnet demo`` (``run_grading_demo``), the README's main job: the SnP expert, the shipped learned policy
  (``agpnet``, docs/learning_results.md) and the random policy for comparison, grading a few seeded Init sites
  through ``evaluate.evaluate``; the metrics table, and the figures of SnP's episode 0.
- ``agpnet pushes`` (``run_pushes``), the soil core alone: seeded Gaussian piles pushed by three blade legs in
  both backends, a PNG of the height maps before and after, and the mass error.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..env import EnvConfig
from ..io import atomic_write
from ..sim import SoilSim
from ..sim.config import SimConfig
from .evaluate import Evaluation, evaluate
from .figures import write_episode_figures


@dataclass(frozen=True)
class DemoResult:
    backend: str
    arch: str
    wall_seconds: float
    sim_seconds: float
    zone_volume_before: float
    zone_volume_after: float
    moved_volume: float
    mass_error_quanta: int
    before: np.ndarray
    after: np.ndarray


def demo_scenario(config: SimConfig, piles: int, seed: int):
    """Piles in a row across the site's middle, the dozer facing them from the left (+x)."""
    rng = np.random.default_rng(seed)
    width, height = config.extent
    ys = (np.arange(piles) + 0.5) * height / piles
    xs = width * (0.45 + 0.1 * rng.random(piles))
    sigma = config.machine.blade.width * (0.25 + 0.1 * rng.random(piles))
    volumes = 0.5 * config.machine.blade.j1265_capacity * (0.5 + rng.random(piles))
    covs = np.stack([np.diag([s**2, s**2]) for s in sigma])
    # One push through every pile, from the left edge to three quarters of the site.
    reach = 0.75 * width - config.machine.blade_offset
    legs = [(np.array([0.02 * width, y, 0.0]), np.array([reach, y, 0.0])) for y in ys]
    return np.stack([xs, ys], axis=1), covs, volumes, legs


def run_backend(config: SimConfig, backend: str, arch: str, piles: int, seed: int) -> DemoResult:
    centers, covs, volumes, legs = demo_scenario(config, piles, seed)
    sim = SoilSim(config, num_envs=1, backend=backend, arch=arch)
    sim.deposit_piles(centers, covs, volumes)
    sim.settle(max_sweeps=2000)
    before, quanta = sim.heights()[0], sim.total_quanta()[0]
    t0, sim_time, moved = time.perf_counter(), 0.0, 0.0
    for start, end in legs:
        leg = sim.drive(start, end, blade_down=True)
        back = sim.drive(end, start, blade_down=False)
        sim_time += float(leg.duration[0] + back.duration[0])
        moved += float(leg.moved_volume[0])
    wall = time.perf_counter() - t0
    after = sim.heights()[0]
    return DemoResult(backend, sim.arch, wall, sim_time, zone_volume(config, before), zone_volume(config, after),
                      moved, int(sim.total_quanta()[0] - quanta), before, after)


def zone_volume(config: SimConfig, h: np.ndarray) -> float:
    """Soil volume (m^3) above the target grade 0 in the grading zone, the left 70 % of the site."""
    zone = h[:, : int(0.7 * config.shape[1])]
    return float(np.clip(zone, 0, None).sum() * config.cell_size**2)


def write_figure(results: list[DemoResult], config: SimConfig, path: Path) -> None:
    """Height maps before and after, one row per backend, written atomically."""
    # matplotlib loads on first use: the light paths and `agpnet --help` do without it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    width, height = config.extent
    top = 1.5 * max(float(r.before.max()) for r in results) or 1.0  # the light model's ridge saturates
    fig, axes = plt.subplots(len(results), 2, figsize=(9, 4.2 * len(results)), squeeze=False)
    for row, r in zip(axes, results):
        for ax, h, stage in zip(row, (r.before, r.after), ("before", "after")):
            im = ax.imshow(h, origin="lower", extent=(0, width, 0, height), vmin=0, vmax=top, cmap="terrain")
            ax.set_title(f"{r.backend} ({r.arch}): {stage}")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
        fig.colorbar(im, ax=row.tolist(), label="height (m)", shrink=0.8)
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    finally:
        plt.close(fig)


def format_table(results: list[DemoResult]) -> str:
    lines = ["| backend | arch | wall (s) | machine time (s) | volume in grading zone before -> after (m^3) | "
             "moved (m^3) | mass error (quanta) |", "|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r.backend} | {r.arch} | {r.wall_seconds:.2f} | {r.sim_seconds:.1f} | "
                     f"{r.zone_volume_before:.3f} -> {r.zone_volume_after:.3f} | {r.moved_volume:.3f} | "
                     f"{r.mass_error_quanta} |")
    return "\n".join(lines)


def run_pushes(out: Path, size: int = 128, piles: int = 3, seed: int = 0, arch: str = "auto") -> list[DemoResult]:
    """Push seeded piles in both backends (``run_backend``) on a ``size`` x ``size`` site and write the figure
    (``write_figure``) to ``out``; ``agpnet pushes``."""
    config = SimConfig.small_dozer(shape=(size, size))
    results = [run_backend(config, backend, arch, piles, seed) for backend in ("taichi", "light")]
    write_figure(results, config, out)
    return results


# --- the grading demo (agpnet demo) ----------------------------------------------------------------------------

GRADING_POLICIES = ("snp", "agpnet", "random")
"""The expert, the shipped learned policy, and the random policy for comparison."""
GRADING_SCENARIO = "init"
GRADING_PREFIX = "snp_init_ep0"
"""File names of the figures: ``{prefix}_trajectory.png``, ``{prefix}_snapshots.png`` and ``{prefix}.gif``."""


@dataclass
class GradingDemo:
    evaluation: Evaluation
    """The ``evaluate.Evaluation`` of every policy on the Init scenario (its episodes included)."""
    figures: list[Path]
    """The figures of SnP's episode 0, in ``write_episode_figures``' order."""


def run_grading_demo(out_dir, episodes: int = 2, seed: int = 0, backend: str = "taichi", arch: str = "auto",
                     max_actions: int | None = None, progress: bool = False) -> GradingDemo:
    """SnP, the shipped policy and the random policy on ``episodes`` Init episodes (episode k reset with ``seed + k``), on
    ``EnvConfig()`` with ``max_actions`` replaced where given, ndarray storage; the dH maps are kept for episode 0
    only, and SnP's are drawn into ``out_dir`` (created if missing) with the prefix ``GRADING_PREFIX``."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir must be a folder (or not exist yet), got the file {str(out)!r}")
    config = EnvConfig() if max_actions is None else dataclasses.replace(EnvConfig(), max_actions=max_actions)
    result = evaluate(list(GRADING_POLICIES), [GRADING_SCENARIO], episodes, seed=seed, config=config,
                      backend=backend, storage="ndarray", arch=arch, progress=progress, record_maps=(0,))
    episode = result.episodes["snp"][GRADING_SCENARIO][0]
    return GradingDemo(result, write_episode_figures(episode, config, out, GRADING_PREFIX))
