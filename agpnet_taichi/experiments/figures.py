"""Episode figures: the paper's Fig. 6 (dH and the dozer's path, stage by stage), before/after snapshots and an
animation, for ``agpnet evaluate --figures`` and ``agpnet render``; and ``noise_figure``, the reward against the
noise level of ``agpnet reproduce noise``.

Everything is drawn on an explicit Agg canvas (a ``Figure`` of its own, no pyplot): it runs headless, changes no
global backend and leaks no figures. Every file is written atomically (``io.atomic_write``), with its format
given explicitly, since the temporary name only keeps the suffix. Conventions are the simulator's: rows along y,
columns along x, cell (i, j) centred at ((j + 0.5) dx, (i + 0.5) dx), origin at the lower left.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..sim.config import SimConfig
from ..env import EnvConfig
from ..io import agg_figure, atomic_write
from ..env.six_legs import BLADE_DOWN, LEG_NAMES
from ..env.episode import Episode

LEGS_PER_ACTION = len(LEG_NAMES)
"""``Episode.trajectory`` holds the start pose, then this many leg ends per action run (a failed action, which
is not run, adds none): the path up to action t is ``trajectory[: 1 + LEGS_PER_ACTION * t]``."""
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")
ANIMATION_SUFFIXES = (".gif", ".mp4")
CMAP = "BrBG_r"
"""Diverging, centred on 0: brown where soil lies above the target (to push), blue-green below (to fill), as
``grading.render_site`` draws it."""
ZONE_COLOUR, PATH_COLOUR, PUSH_COLOUR = "tab:green", "tab:red", "black"
DOZER_COLOUR, PAST_COLOUR = "gold", "0.45"


# --- checks -------------------------------------------------------------------------------------------------


def _site(config) -> SimConfig:
    """The site and machine of an ``EnvConfig`` (or a bare ``SimConfig``)."""
    if isinstance(config, EnvConfig):
        return config.sim
    if isinstance(config, SimConfig):
        return config
    raise ValueError(f"config must be an EnvConfig (or a SimConfig), got {type(config).__name__}")


def _check_episode(episode: Episode, sim: SimConfig) -> int:
    """Check the arrays the figures read against each other and the site, before anything is drawn; returns T."""
    if not isinstance(episode, Episode):
        raise ValueError(f"episode must be an Episode, got {type(episode).__name__}")
    if episode.maps is None:
        raise ValueError("episode has no dH maps: record them with run_episodes(record_maps=True) to draw figures")
    actions, poses = np.asarray(episode.actions), np.asarray(episode.poses)
    maps, traj = np.asarray(episode.maps), np.asarray(episode.trajectory)
    t = len(actions)
    if poses.shape != (t + 1, 3):
        raise ValueError(f"episode.poses must have shape (T + 1, 3) = ({t + 1}, 3) for T = {t} actions, got "
                         f"{poses.shape}")
    if maps.shape != (t + 1, *sim.shape):
        raise ValueError(f"episode.maps must have shape (T + 1, H, W) = ({t + 1}, {sim.shape[0]}, {sim.shape[1]}) "
                         f"for T = {t} actions on the config's site, got {maps.shape}")
    if not np.isfinite(maps).all():
        raise ValueError("episode.maps must be finite")
    if traj.ndim != 2 or traj.shape[1] != 3:
        raise ValueError(f"episode.trajectory must have shape (K, 3), got {traj.shape}")
    if episode.target_zone is not None and np.shape(episode.target_zone) != sim.shape:
        raise ValueError(f"episode.target_zone must have shape {sim.shape} (the site), got "
                         f"{np.shape(episode.target_zone)}")
    return t


def _check_number(name: str, value, low: float, high: float) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real) or not (low < value <= high):
        raise ValueError(f"{name} must be a number in ({low:g}, {high:g}], got {value!r}")
    return float(value)


def _check_dpi(dpi) -> float:
    return _check_number("dpi", dpi, 0, 1000)


def _check_suffix(path, accepted: Sequence[str], what: str) -> Path:
    path = Path(path)
    if path.suffix.lower() not in accepted:
        raise ValueError(f"path must end in one of {', '.join(accepted)} for {what}, got {str(path)!r}")
    return path


# --- drawing ------------------------------------------------------------------------------------------------


def _panel_size(sim: SimConfig) -> tuple[float, float]:
    """Inches for one map panel with its labels, keeping the site's aspect."""
    width, height = sim.extent
    return 3.6, max(1.6, 3.6 * height / width) + 0.7


def _limit(maps: np.ndarray) -> float:
    """Symmetric colour limit: one scale for every map of a figure, so that they compare."""
    return max(float(np.abs(maps).max()), 1e-6)


def _cut(t: int, trajectory: np.ndarray) -> int:
    """How many trajectory poses lie on the path up to (before) action t."""
    return min(1 + LEGS_PER_ACTION * t, len(trajectory))


def _dozer(pose: np.ndarray, sim: SimConfig) -> np.ndarray:
    """The dozer's triangle (3, 2), as ``grading.render_site`` draws it: the tip at the blade, the base across the
    blade's width half a machine length behind the reference point."""
    m = sim.machine
    f = np.array([math.cos(pose[2]), math.sin(pose[2])])
    left = np.array([-f[1], f[0]])
    tip = pose[:2] + m.blade_offset * f
    tail = pose[:2] - 0.5 * m.length * f
    return np.stack([tip, tail + 0.5 * m.blade.width * left, tail - 0.5 * m.blade.width * left])


def _push_segments(points: np.ndarray) -> list[np.ndarray]:
    """The blade-down segments of a path (``points`` from the start pose on)."""
    return [points[k:k + 2] for k in range(len(points) - 1) if BLADE_DOWN[k % LEGS_PER_ACTION]]


def _draw_map(ax, dh: np.ndarray, sim: SimConfig, limit: float, zone: np.ndarray | None):
    """dH in metres over the site, with the target zone's outline along the cell edges."""
    width, height = sim.extent
    image = ax.imshow(dh, origin="lower", extent=(0, width, 0, height), cmap=CMAP, vmin=-limit, vmax=limit,
                      interpolation="nearest")
    if zone is not None and np.any(zone):
        # Padded with False so that a zone touching the border still closes; level 0.5 runs along cell edges.
        dx = sim.cell_size
        ax.contour(np.pad(np.asarray(zone, np.float64), 1), levels=[0.5], origin="lower",
                   extent=(-dx, width + dx, -dx, height + dx), colors=ZONE_COLOUR, linewidths=1.0)
    ax.set_xlim(0, width)
    ax.set_ylim(0, height)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return image


def _draw_path(ax, trajectory: np.ndarray, cut: int) -> None:
    # matplotlib loads on first use: the light paths and `agpnet --help` do without it
    from matplotlib.collections import LineCollection

    points = np.asarray(trajectory)[:cut, :2]
    if len(points) > 1:
        ax.plot(points[:, 0], points[:, 1], color=PATH_COLOUR, linewidth=0.8)
        ax.add_collection(LineCollection(_push_segments(points), colors=PUSH_COLOUR, linewidths=1.8))


def _draw_dozer(ax, pose: np.ndarray, sim: SimConfig, filled: bool = True, colour: str = DOZER_COLOUR):
    # matplotlib loads on first use: the light paths and `agpnet --help` do without it
    from matplotlib.patches import Polygon

    # Translucent: the machine is large against the site, and the soil under it must stay readable.
    patch = Polygon(_dozer(pose, sim), closed=True, facecolor=colour if filled else "none",
                    edgecolor="black" if filled else colour, linewidth=0.8, alpha=0.75 if filled else 1.0, zorder=3)
    ax.add_patch(patch)
    return patch


def _legend(fig, past: bool) -> None:
    # matplotlib loads on first use: the light paths and `agpnet --help` do without it
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=DOZER_COLOUR, edgecolor="black", alpha=0.75,
                     label="action start" if past else "dozer")]
    if past:
        handles += [Patch(facecolor="none", edgecolor=PAST_COLOUR, label="earlier starts"),
                    Patch(facecolor="none", edgecolor="black", label="stage end")]
    handles += [Line2D([], [], color=PATH_COLOUR, linewidth=0.8, label="path"),
                Line2D([], [], color=PUSH_COLOUR, linewidth=1.8, label="push (blade down)"),
                Line2D([], [], color=ZONE_COLOUR, linewidth=1.0, label="target zone")]
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize="small", frameon=False)


def _outcome(episode: Episode) -> str:
    state = "done" if episode.done else "failed" if episode.failed else "truncated" if episode.truncated else "ended"
    return f"{episode.policy} on {episode.scenario}, seed {episode.seed}, {state}"


def _save(fig, path: Path, dpi: float) -> Path:
    fmt = path.suffix.lower()[1:]
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format=fmt, dpi=dpi))


# --- figures ------------------------------------------------------------------------------------------------


def stage_ranges(actions: int, stages: int) -> list[tuple[int, int]]:
    """The episode's actions split into consecutive chunks [a, b) of near-equal size: ``stages`` of them, or one
    per action when there are fewer actions (no empty panel), or a single empty chunk for an episode with none."""
    if isinstance(stages, bool) or not isinstance(stages, (int, np.integer)) or stages < 1:
        raise ValueError(f"stages must be an integer >= 1, got {stages!r}")
    if actions == 0:
        return [(0, 0)]
    chunks = np.array_split(np.arange(actions), min(int(stages), actions))
    return [(int(c[0]), int(c[-1]) + 1) for c in chunks]


def trajectory_figure(episode: Episode, config: EnvConfig, path: str | os.PathLike, stages: int = 3, *,
                      dpi: float = 100) -> Path:
    """The paper's Fig. 6: one column per stage of the episode (its actions in ``stages`` consecutive chunks),
    each the dH map at the end of the stage, the dozer's triangle where each of the stage's actions started
    (earlier starts as grey outlines, the pose at the stage's end as a black outline), the legs' path so far
    (pushes thicker) and the target zone's outline. PNG, PDF or SVG by the suffix."""
    sim = _site(config)
    path = _check_suffix(path, FIGURE_SUFFIXES, "a figure")
    dpi = _check_dpi(dpi)
    ranges = stage_ranges(_check_episode(episode, sim), stages)
    maps, poses, traj = np.asarray(episode.maps), np.asarray(episode.poses), np.asarray(episode.trajectory)
    rewards = np.asarray(episode.rewards, np.float64)
    shown = maps[[b for _, b in ranges]]
    limit = _limit(shown)
    w, h = _panel_size(sim)
    fig = agg_figure((w * len(ranges) + 0.8, h + 0.6), dpi)
    axes = fig.subplots(1, len(ranges), squeeze=False)[0]
    for ax, (a, b), dh in zip(axes, ranges, shown):
        image = _draw_map(ax, dh, sim, limit, episode.target_zone)
        _draw_path(ax, traj, _cut(b, traj))
        for t in range(a):
            _draw_dozer(ax, poses[t], sim, filled=False, colour=PAST_COLOUR)
        for t in range(a, b):
            _draw_dozer(ax, poses[t], sim)
        _draw_dozer(ax, poses[b], sim, filled=False, colour="black")
        span = ("no actions" if b == a else f"action {b} of {len(episode.actions)}" if b == a + 1
                else f"actions {a + 1}-{b} of {len(episode.actions)}")
        ax.set_title(f"{span}\n$R$ = {rewards[:b].sum():.2f} of $R_T$ = {episode.total_reward:.2f}", fontsize="medium")
    fig.colorbar(image, ax=list(axes), label="dH = H - H_des (m)", shrink=0.9)
    fig.suptitle(f"{_outcome(episode)}: $R_T$ = {episode.total_reward:.2f}")
    _legend(fig, past=True)
    return _save(fig, path, dpi)


def snapshot_figure(episode: Episode, config: EnvConfig, path: str | os.PathLike, *, dpi: float = 100) -> Path:
    """dH before the first action and at the end, side by side on one colour scale, with the whole path and the
    dozer at its first and last pose, and the paper's four metrics in the title."""
    sim = _site(config)
    path = _check_suffix(path, FIGURE_SUFFIXES, "a figure")
    dpi = _check_dpi(dpi)
    t = _check_episode(episode, sim)
    maps, poses, traj = np.asarray(episode.maps), np.asarray(episode.poses), np.asarray(episode.trajectory)
    limit = _limit(maps[[0, -1]])
    w, h = _panel_size(sim)
    fig = agg_figure((2 * w + 0.8, h + 0.9), dpi)
    before, after = fig.subplots(1, 2, squeeze=True)
    image = _draw_map(before, maps[0], sim, limit, episode.target_zone)
    _draw_dozer(before, poses[0], sim)
    before.set_title(f"before\nvolume {episode.volume_first:.3g} m$^3$, height {episode.height_first:.3g} m",
                     fontsize="medium")
    _draw_map(after, maps[-1], sim, limit, episode.target_zone)
    _draw_path(after, traj, len(traj))
    _draw_dozer(after, poses[-1], sim)
    after.set_title(f"after {t} actions\nvolume {episode.volume:.3g} m$^3$, height {episode.height:.3g} m",
                    fontsize="medium")
    fig.colorbar(image, ax=[before, after], label="dH = H - H_des (m)", shrink=0.9)
    fig.suptitle(f"{_outcome(episode)}\nvolume {episode.volume:.3g} m$^3$, height {episode.height:.3g} m, "
                 f"time {episode.time:.0f} s, reward $R_T$ = {episode.total_reward:.2f}")
    _legend(fig, past=False)
    return _save(fig, path, dpi)


def episode_animation(episode: Episode, config: EnvConfig, path: str | os.PathLike, fps: float = 4, *,
                      dpi: float = 80) -> Path:
    """The episode as a movie of T + 1 frames: frame t is dH before action t (the last, t = T, the end) with the
    dozer at ``poses[t]`` and the path so far, on one colour scale. GIF (Pillow) or, through OpenCV's bundled
    FFmpeg, MP4 (MPEG-4 part 2), by the suffix."""
    sim = _site(config)
    path = _check_suffix(path, ANIMATION_SUFFIXES, "an animation")
    fps = _check_number("fps", fps, 0, 100)  # GIF delays are in 1/100 s
    dpi = _check_dpi(dpi)
    t_total = _check_episode(episode, sim)
    maps, poses, traj = np.asarray(episode.maps), np.asarray(episode.poses), np.asarray(episode.trajectory)
    rewards = np.asarray(episode.rewards, np.float64)
    # matplotlib loads on first use: the light paths and `agpnet --help` do without it
    from matplotlib.collections import LineCollection

    w, h = _panel_size(sim)
    fig = agg_figure((w + 1.0, h + 0.5), dpi)
    ax = fig.subplots()
    image = _draw_map(ax, maps[0], sim, _limit(maps), episode.target_zone)
    fig.colorbar(image, ax=ax, label="dH (m)", shrink=0.9)
    (line,) = ax.plot([], [], color=PATH_COLOUR, linewidth=0.8)
    pushes = ax.add_collection(LineCollection([], colors=PUSH_COLOUR, linewidths=1.8))
    dozer = _draw_dozer(ax, poses[0], sim)
    title = ax.set_title("", fontsize="medium")

    def draw(t: int) -> None:
        image.set_data(maps[t])
        points = traj[:_cut(t, traj), :2]
        line.set_data(points[:, 0], points[:, 1])
        pushes.set_segments(_push_segments(points))
        dozer.set_xy(_dozer(poses[t], sim))
        step = f"before action {t + 1} of {t_total}" if t < t_total else f"end, after {t_total} actions"
        title.set_text(f"{episode.policy} on {episode.scenario}: {step}\n$R$ = {rewards[:t].sum():.2f}")

    if path.suffix.lower() == ".gif":
        def write(tmp: str) -> None:
            # matplotlib loads on first use: the light paths and `agpnet --help` do without it
            from matplotlib.animation import PillowWriter

            writer = PillowWriter(fps=fps)
            with writer.saving(fig, tmp, dpi):
                for t in range(t_total + 1):
                    draw(t)
                    writer.grab_frame()
    else:
        def write(tmp: str) -> None:
            # cv2 loads on first use: only an .mp4 needs it
            import cv2

            video = None
            try:
                for t in range(t_total + 1):
                    draw(t)
                    fig.canvas.draw()
                    rgba = np.asarray(fig.canvas.buffer_rgba())
                    frame = np.ascontiguousarray(rgba[: rgba.shape[0] // 2 * 2, : rgba.shape[1] // 2 * 2, 2::-1])
                    if video is None:
                        video = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                                (frame.shape[1], frame.shape[0]))
                        if not video.isOpened():
                            raise RuntimeError("OpenCV could not open an MP4 (mp4v) writer; write a .gif instead")
                    video.write(frame)
            finally:
                if video is not None:
                    video.release()

    return atomic_write(path, write)


def write_episode_figures(episode: Episode, config: EnvConfig, out_dir: str | os.PathLike, prefix: str, *,
                          stages: int = 3, fps: float = 4, dpi: float = 100) -> list[Path]:
    """Everything ``agpnet evaluate --figures`` and ``agpnet render`` write for one episode, into ``out_dir``
    (created if missing): ``{prefix}_trajectory.png``, ``{prefix}_snapshots.png`` and ``{prefix}.gif``; returns
    their paths in that order; the GIF at no more than 80 dpi, to stay light. The inputs are all checked before any
    file is written."""
    if not isinstance(prefix, str) or not prefix or prefix != Path(prefix).name or prefix.startswith("."):
        raise ValueError(f"prefix must be a non-empty file name without a directory or a leading '.', got "
                         f"{prefix!r}")
    sim = _site(config)
    _check_episode(episode, sim)
    stage_ranges(len(episode.actions), stages)
    _check_number("fps", fps, 0, 100)
    _check_dpi(dpi)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [trajectory_figure(episode, config, out / f"{prefix}_trajectory.png", stages, dpi=dpi),
            snapshot_figure(episode, config, out / f"{prefix}_snapshots.png", dpi=dpi),
            episode_animation(episode, config, out / f"{prefix}.gif", fps, dpi=min(dpi, 80))]  # a light GIF


def noise_figure(levels: Sequence[float], curves: dict[str, Sequence[tuple[float, float]]], path, *,
                 xlabel: str = "noise level (multiple of the study's noise)", ylabel: str = "reward",
                 title: str | None = None, dpi: float = 100) -> Path:
    """A line per policy of a metric against the noise level: ``curves[label]`` holds one (mean, standard error)
    per level of ``levels`` (ascending, >= 0), drawn as the mean with an error bar of one standard error. Written
    atomically to ``path`` (.png, .pdf or .svg); everything is checked before anything is drawn."""
    path = _check_suffix(path, FIGURE_SUFFIXES, "noise figure")
    _check_dpi(dpi)
    xs = np.asarray(levels, np.float64)
    if xs.ndim != 1 or not len(xs) or not np.all(np.isfinite(xs)) or xs.min() < 0 or np.any(np.diff(xs) <= 0):
        raise ValueError(f"levels must be one or more finite ascending numbers >= 0, got {levels!r}")
    if not isinstance(curves, dict) or not curves:
        raise ValueError("curves must be a non-empty dict {label: [(mean, se) per level]}")
    arrays = {}
    for label, points in curves.items():
        a = np.asarray(points, np.float64)
        if a.shape != (len(xs), 2) or not np.all(np.isfinite(a)) or a[:, 1].min() < 0:
            raise ValueError(f"curves[{label!r}] must hold one finite (mean, se >= 0) per level, shape "
                             f"({len(xs)}, 2), got {a.shape}")
        arrays[str(label)] = a
    fig = agg_figure((5.2, 3.4), dpi)
    ax = fig.add_subplot()
    for label, a in arrays.items():
        ax.errorbar(xs, a[:, 0], yerr=a[:, 1], marker="o", capsize=3, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_xticks(xs)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    if title:
        ax.set_title(title, fontsize="medium")
    return _save(fig, path, dpi)
