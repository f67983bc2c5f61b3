"""Depth frames to a height map on the simulator's grid (paper, section III-C).

``project_depth`` composes the steps, each usable on its own:

1. back-projection: ``perception.depth_to_points`` turns a depth frame (mm along the optical axis, 0 = no
   reading) into camera-frame points through the pinhole ``Intrinsics``;
2. world transform: ``CameraPose.to_world`` (the pose from ``aruco.calibrate``, or from
   ``estimate_base_plane`` when there is no calibration) puts them in the world frame (m, z up, base plane
   z = 0); points more than ``max_relief`` off the base plane (the room's floor, a hand) are dropped;
3. orthographic rasterization (``rasterize``): each point falls straight down into the cell of the
   ``SimConfig`` grid under it (cell [i, j] covers x in origin_x + [j, j + 1) dx, y in origin_y + [i, i + 1) dx,
   as ``SoilSim``'s: rows along y, columns along x); a cell's height is the mean z of its points, NaN if none;
4. temporal filtering (``temporal_median``): over K frames, each cell takes the median of its per-frame means,
   frames that saw nothing there left out (a zero pixel never counts as a height);
5. hole filling (``fill_holes``): cells no frame saw take the mean of their nearest seen cells, ring by ring
   inwards (``perception``'s nearest fill).

Refusals rather than garbage: a frame with fewer than ``min_valid_pixels`` readings (an all-zero frame, a
covered lens) raises ``DepthFrameError``, and so does a result in which fewer than ``min_coverage`` of the
grid's cells were seen (a wrong pose, a grid off the sandbox). ``ProjectedHeights.observed`` tells which cells
were measured and which were filled.

The camera pose must be the *depth* camera's. A Kinect-style RGB-D camera that registers its colour image to
the depth image has one pose for both; otherwise compose the colour camera's ArUco pose with the colour-to-depth
extrinsics first.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np

from ..sim.config import SimConfig
from .aruco import CameraPose
from .perception import Intrinsics, check_roi, depth_to_points, fill_from_nearest, plane_axes, sand_points

__all__ = [
    "DepthFrameError",
    "ProjectedHeights",
    "depth_to_world",
    "estimate_base_plane",
    "fill_holes",
    "project_depth",
    "rasterize",
    "temporal_median",
]


class DepthFrameError(ValueError):
    """A depth frame (or a set of them) that cannot give a height map: too few readings, or too little of the
    grid seen."""


class ProjectedHeights(NamedTuple):
    """What ``project_depth`` gives. Unpacks as ``(heights, observed, camera_pose, coverage)``."""

    heights: np.ndarray
    """(H, W) float64 heights (m) above the base plane on the ``SimConfig`` grid, holes filled."""
    observed: np.ndarray
    """(H, W) bool: the cells some frame measured (the others were filled from their neighbours)."""
    camera_pose: CameraPose
    """The pose used: the one given, or the one ``estimate_base_plane`` found."""
    coverage: float
    """The fraction of the grid's cells that were measured."""


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _check_config(config) -> SimConfig:
    if not isinstance(config, SimConfig):
        raise ValueError(f"config must be a SimConfig (the grid's shape and cell_size), got {type(config).__name__}")
    return config


def _check_pair(name: str, value) -> tuple[float, float]:
    try:
        a, b = value
        ok = _is_real(a) and _is_real(b) and math.isfinite(a) and math.isfinite(b)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name} must be two finite numbers (x, y) in m, got {value!r}")
    return float(a), float(b)


def _check_frames(frames) -> list[np.ndarray]:
    """One (rows, cols) frame, a (K, rows, cols) stack or a sequence of frames, as a list of 2D arrays."""
    if isinstance(frames, np.ndarray):
        stack = [frames] if frames.ndim == 2 else list(frames) if frames.ndim == 3 else None
    elif isinstance(frames, (list, tuple)):
        stack = [np.asarray(f) for f in frames]
    else:
        stack = None
    if not stack or any(f.ndim != 2 or f.size == 0 for f in stack):
        shape = getattr(frames, "shape", None)
        raise ValueError(f"frames must be one depth frame (rows, cols), a (K, rows, cols) stack or a non-empty "
                         f"sequence of frames, got {type(frames).__name__}" + (f" of shape {shape}" if shape else ""))
    if any(f.shape != stack[0].shape for f in stack):
        raise ValueError(f"frames must all have the same shape, got {sorted({f.shape for f in stack})}")
    if any(f.dtype.kind not in "uif" for f in stack):
        raise ValueError(f"frames must hold integer or float millimetres, got dtype {stack[0].dtype}")
    return stack


# ---- steps ----------------------------------------------------------------------------------------------
def depth_to_world(depth_mm, intrinsics: Intrinsics, camera_pose: CameraPose, roi=None) -> np.ndarray:
    """The (N, 3) world points (m) of a depth frame's readings: ``perception.depth_to_points`` (same
    ``depth_mm``, ``intrinsics`` and ``roi`` conventions) then ``camera_pose.to_world``."""
    if not isinstance(camera_pose, CameraPose):
        raise ValueError(f"camera_pose must be a CameraPose, got {type(camera_pose).__name__}")
    return camera_pose.to_world(depth_to_points(depth_mm, intrinsics, roi))


def rasterize(points, config: SimConfig, origin=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic rasterization of world ``points`` (N, 3) m onto ``config``'s grid whose cell [0, 0] has its
    outer corner at world ``origin`` (x, y): returns the (H, W) mean z per cell (NaN where no point fell) and
    the (H, W) point counts. Points outside the grid are ignored."""
    config = _check_config(config)
    ox, oy = _check_pair("origin", origin)
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"points must be a finite (N, 3) array, got shape {p.shape}")
    rows, cols = config.shape
    dx = config.cell_size
    j = np.floor((p[:, 0] - ox) / dx).astype(np.int64)
    i = np.floor((p[:, 1] - oy) / dx).astype(np.int64)
    inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
    flat = i[inside] * cols + j[inside]
    count = np.bincount(flat, minlength=rows * cols).reshape(rows, cols)
    total = np.bincount(flat, weights=p[inside, 2], minlength=rows * cols).reshape(rows, cols)
    mean = np.divide(total, count, out=np.full((rows, cols), np.nan), where=count > 0)
    return mean, count


def temporal_median(grids) -> np.ndarray:
    """Per-cell median over K height grids (K, H, W) (or a sequence of (H, W)), NaN cells (not seen in that
    frame) left out; NaN where no frame saw the cell."""
    stack = np.asarray(grids, dtype=np.float64)
    if stack.ndim == 2:
        return stack.copy()
    if stack.ndim != 3 or stack.shape[0] == 0:
        raise ValueError(f"grids must be (K, H, W) or (H, W), got shape {stack.shape}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN cells stay NaN
        return np.nanmedian(stack, axis=0)


def fill_holes(heights) -> np.ndarray:
    """The (H, W) ``heights`` with their NaN cells filled from the nearest finite ones (ring by ring inwards,
    each new cell the mean of its already filled 8-neighbours). Refuses an all-NaN grid."""
    h = np.asarray(heights, dtype=np.float64)
    if h.ndim != 2:
        raise ValueError(f"heights must be (H, W), got shape {h.shape}")
    valid = np.isfinite(h)
    if not valid.any():
        raise DepthFrameError("no cell of the grid has a height: nothing to fill the holes from")
    return h.copy() if valid.all() else fill_from_nearest(h, valid)


def estimate_base_plane(depth_mm, intrinsics: Intrinsics, roi=None, *, centre=(0.0, 0.0),
                        max_relief: float = 0.25) -> CameraPose:
    """A world frame for an uncalibrated camera, from the sand's own base plane.

    A robust plane (``perception.fit_plane``: iterative outlier trimming, so a mound or the floor beside the box
    do not tilt it) through the frame's points in ``roi`` becomes z = 0, its normal (towards the camera) +z; world
    x is the camera's x axis (image columns) projected onto the plane, y = z x x (up the image). The origin is
    placed so that the centre of the sand's footprint (the 2nd to 98th percentile box of the points within
    ``max_relief`` m of the plane) lands at world ``centre`` (x, y). Returns the camera's ``CameraPose`` in that
    frame.
    """
    cx, cy = _check_pair("centre", centre)
    if not (_is_real(max_relief) and math.isfinite(max_relief) and max_relief > 0):
        raise ValueError(f"max_relief must be a finite number > 0 (m), got {max_relief!r}")
    try:
        near, plane = sand_points(depth_mm, intrinsics, roi, max_relief)
    except ValueError as err:
        raise DepthFrameError(str(err)) from err
    x_axis, y_axis = plane_axes(plane)
    a = np.percentile(near @ x_axis, [2, 98]).mean()
    b = np.percentile(near @ y_axis, [2, 98]).mean()
    foot = a * x_axis + b * y_axis - plane.offset * plane.normal  # on the plane, camera frame
    origin = foot - cx * x_axis - cy * y_axis
    rotation = np.column_stack([x_axis, y_axis, plane.normal])  # world axes as camera-frame columns
    return CameraPose(rotation, origin)


# ---- composed -------------------------------------------------------------------------------------------
def project_depth(frames, intrinsics: Intrinsics, config: SimConfig, camera_pose: CameraPose | None = None, *,
                  roi=None, origin=(0.0, 0.0), max_relief: float = 0.25, min_valid_pixels: int = 500,
                  min_coverage: float = 0.5, base_percentile: float | None = None) -> ProjectedHeights:
    """A height map on ``config``'s grid from one depth frame or several (a temporal median).

    ``frames``: a (rows, cols) depth frame in mm (0 = no reading), a (K, rows, cols) stack or a sequence of
    frames from a still camera; ``intrinsics``: the depth camera's; ``config``: gives the grid's ``shape`` and
    ``cell_size``; ``camera_pose``: world to depth camera (``aruco.calibrate``), or None to estimate the base
    plane from the frames (``estimate_base_plane`` on their per-pixel median, the grid centred on the sand's
    footprint); ``roi``: (row0, row1, col0, col1) pixels to use, None for all; ``origin``: world (x, y) of the
    outer corner of cell [0, 0]; ``max_relief``: points farther than this (m) from the base plane are dropped;
    ``min_valid_pixels``: the fewest readings a frame may have in ``roi``; ``min_coverage``: the smallest
    fraction of the grid's cells that must be seen; ``base_percentile``: only with ``camera_pose`` None, lower
    the estimated base plane so that this percentile of the cells is at height 0 (as
    ``perception.sandbox_height_map`` does: the fitted plane is the sand's mean surface, so a mound leaves sand
    below it; 1.0 makes the lowest sand the base) and shift the returned pose with it.

    Returns ``ProjectedHeights``. Raises ``DepthFrameError`` for a frame with too few readings (naming it) or
    too little of the grid seen, ``ValueError`` for malformed arguments.
    """
    stack = _check_frames(frames)
    config = _check_config(config)
    ox, oy = _check_pair("origin", origin)
    if camera_pose is not None and not isinstance(camera_pose, CameraPose):
        raise ValueError(f"camera_pose must be a CameraPose or None, got {type(camera_pose).__name__}")
    if not (isinstance(min_valid_pixels, int) and not isinstance(min_valid_pixels, bool) and min_valid_pixels >= 3):
        raise ValueError(f"min_valid_pixels must be an integer >= 3, got {min_valid_pixels!r}")
    if not (_is_real(min_coverage) and 0 < min_coverage <= 1):
        raise ValueError(f"min_coverage must be a number in (0, 1], got {min_coverage!r}")
    if not (_is_real(max_relief) and math.isfinite(max_relief) and max_relief > 0):
        raise ValueError(f"max_relief must be a finite number > 0 (m), got {max_relief!r}")
    if base_percentile is not None and (camera_pose is not None or not (
            _is_real(base_percentile) and 0 <= base_percentile <= 100)):
        raise ValueError(f"base_percentile must be None or, without a camera_pose, a number in [0, 100]; got "
                         f"{base_percentile!r}" + (" with a camera_pose" if camera_pose is not None else ""))
    window = None if roi is None else check_roi(roi, stack[0].shape)
    for k, f in enumerate(stack):
        w = np.asarray(f, dtype=np.float64)
        w = w if window is None else w[window[0]:window[1], window[2]:window[3]]
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"depth_mm must be finite and >= 0 (0 = no reading) inside the roi: frame {k} is not")
        n = int(np.count_nonzero(w))
        if n < min_valid_pixels:
            where = "" if roi is None else f" inside roi {tuple(roi)}"
            raise DepthFrameError(f"depth frame {k} has {n} valid (non-zero) pixels{where}; at least "
                                  f"min_valid_pixels = {min_valid_pixels} are needed (is the lens covered, the "
                                  f"camera off or the frame all zeros?)")
    if camera_pose is None:
        reference = stack[0] if len(stack) == 1 else _median_depth(stack)
        ex, ey = config.extent
        camera_pose = estimate_base_plane(reference, intrinsics, roi, centre=(ox + ex / 2, oy + ey / 2),
                                          max_relief=max_relief)
    grids = []
    for f in stack:
        points = depth_to_world(f, intrinsics, camera_pose, roi)
        points = points[np.abs(points[:, 2]) <= max_relief]
        grids.append(rasterize(points, config, (ox, oy))[0] if len(points) else np.full(config.shape, np.nan))
    heights = temporal_median(np.stack(grids))
    observed = np.isfinite(heights)
    coverage = float(observed.mean())
    if coverage < min_coverage:
        raise DepthFrameError(f"only {100 * coverage:.1f} % of the grid's {config.shape} cells were seen "
                              f"(min_coverage = {100 * min_coverage:.0f} %): the camera pose, the origin or the "
                              f"grid does not match the sandbox in view")
    heights = fill_holes(heights)
    if base_percentile is not None:
        dz = float(np.percentile(heights, base_percentile))
        heights -= dz
        r = camera_pose.rotation
        camera_pose = CameraPose(r, camera_pose.translation + dz * r[:, 2])  # world z' = z - dz
    return ProjectedHeights(heights, observed, camera_pose, coverage)


def _median_depth(stack: list[np.ndarray]) -> np.ndarray:
    """Per-pixel median depth (mm) over frames, zeros (no reading) left out; 0 where no frame has a reading."""
    d = np.stack([np.asarray(f, dtype=np.float64) for f in stack])
    d[~(d > 0)] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m = np.nanmedian(d, axis=0)
    return np.nan_to_num(m, nan=0.0)
