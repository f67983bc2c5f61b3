"""Depth camera to height map: turn a depth image of a sandbox into soil heights for ``SoilSim``.

The pipeline is four small numpy steps, each usable on its own:

1. ``depth_to_points``: back-project a depth image (mm along the optical axis) through pinhole ``Intrinsics``
   into an (N, 3) point cloud in the camera frame (m; x right, y down, z along the optical axis).
2. ``fit_plane``: a robust plane through the points (least squares with iterative outlier trimming), its unit
   normal turned towards the camera.
3. ``height_map``: project the points orthographically onto that plane and average their heights above it on a
   regular grid in the plane's own 2D frame; empty cells are filled from their nearest filled cells.
4. ``sandbox_height_map``: the three composed for a real sandbox frame, with the floor and room cut away and
   the heights shifted so that the lowest sand is at 0.

Conventions. A ``Plane`` is ``normal . p + offset = 0`` with ``normal`` a unit vector pointing towards the
camera, so ``plane.height(p) = normal . p + offset`` is the height of ``p`` above the plane (m, positive towards
the camera) and ``offset`` is the camera's own height above it. The plane's 2D frame (``plane_axes``) is
right-handed with the normal as "up": ``x_axis`` is the camera's x axis (image columns) projected onto the plane,
``y_axis = normal x x_axis``. A height map's columns run along ``x_axis`` and its rows along ``y_axis``, as
``SoilSim``'s do (rows along y, columns along x); seen from the camera, which looks down, row 0 is therefore at the
*bottom* of the image (``np.flipud`` shows the map the way the image does).

Only numpy is used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "HeightMap",
    "Intrinsics",
    "Plane",
    "check_roi",
    "depth_to_points",
    "fill_from_nearest",
    "fit_plane",
    "height_map",
    "plane_axes",
    "sand_points",
    "sandbox_height_map",
]

_MM = 1e-3
"""Metres per millimetre."""


# ---- camera ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth camera, in pixels: focal lengths ``fx``, ``fy`` and principal point
    ``(cx, cy)`` (column, row). A pixel at column ``u``, row ``v`` with depth ``z`` (m along the optical axis)
    is the point ``((u - cx) z / fx, (v - cy) z / fy, z)``."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (_is_real(value) and math.isfinite(value) and value > 0):
                raise ValueError(f"intrinsics.{name} must be a finite number > 0 (pixels), got {value!r}")
        for name in ("cx", "cy"):
            value = getattr(self, name)
            if not (_is_real(value) and math.isfinite(value)):
                raise ValueError(f"intrinsics.{name} must be a finite number (pixels), got {value!r}")

    @classmethod
    def kinect_v2(cls) -> Intrinsics:
        """Typical factory values of a Microsoft Kinect v2 depth camera (512 x 424 pixels, about 70.6 x 60
        degrees): fx = fy = 365 px, cx = 256 px, cy = 208 px. Units differ by a few pixels."""
        return cls(fx=365.0, fy=365.0, cx=256.0, cy=208.0)


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def check_roi(roi, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    rows, cols = shape
    ok = isinstance(roi, (tuple, list)) and len(roi) == 4 and all(
        isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in roi)
    if ok:
        r0, r1, c0, c1 = (int(v) for v in roi)
        ok = 0 <= r0 < r1 <= rows and 0 <= c0 < c1 <= cols
    if not ok:
        raise ValueError(f"roi must be four integers (row0, row1, col0, col1) with 0 <= row0 < row1 <= {rows} and "
                         f"0 <= col0 < col1 <= {cols}, got {roi!r}")
    return r0, r1, c0, c1


def depth_to_points(depth_mm, intrinsics: Intrinsics, roi=None) -> np.ndarray:
    """Back-project a depth image into camera-frame points.

    ``depth_mm``: (rows, cols) array of integer or float depths in millimetres along the optical axis, 0 where
    the camera has no reading (a Kinect's ``uint16`` frame as it comes). ``intrinsics``: the camera's
    ``Intrinsics``, in pixels of that image. ``roi``: ``(row0, row1, col0, col1)``, half-open pixel ranges of the
    full image to keep, or None for all of it; the pixel coordinates stay those of the full image.

    Returns an (N, 3) float64 array of points (m) in the camera frame (x right, y down, z along the optical
    axis), one per non-zero pixel of the ROI, in row-major pixel order.
    """
    depth = np.asarray(depth_mm)
    if depth.ndim != 2 or depth.size == 0:
        raise ValueError(f"depth_mm must be a non-empty 2D (rows, cols) image, got shape {depth.shape}")
    if depth.dtype.kind not in "uif":
        raise ValueError(f"depth_mm must hold integer or float millimetres, got dtype {depth.dtype}")
    if not isinstance(intrinsics, Intrinsics):
        raise ValueError(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")
    r0, r1, c0, c1 = (0, depth.shape[0], 0, depth.shape[1]) if roi is None else check_roi(roi, depth.shape)
    window = depth[r0:r1, c0:c1].astype(np.float64)
    if not np.all(np.isfinite(window)) or np.any(window < 0):
        raise ValueError("depth_mm must be finite and >= 0 (0 = no reading) inside the roi")
    rows, cols = np.nonzero(window > 0)
    if rows.size == 0:
        where = "" if roi is None else f" inside roi {tuple(roi)}"
        raise ValueError(f"depth_mm has no reading (all zero){where}")
    z = window[rows, cols] * _MM
    x = (cols + c0 - intrinsics.cx) * z / intrinsics.fx
    y = (rows + r0 - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1)


# ---- plane ----------------------------------------------------------------------------------------------
class Plane(NamedTuple):
    """The plane ``normal . p + offset = 0`` in the camera frame: ``normal`` (3,) a unit vector towards the
    camera, ``offset`` (m) the camera's height above the plane. Unpacks as ``(normal, offset)``."""

    normal: np.ndarray
    offset: float

    def height(self, points) -> np.ndarray:
        """Signed height (m) of ``points`` (..., 3) above the plane, positive towards the camera."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.offset

    def shifted(self, dh: float) -> Plane:
        """The parallel plane ``dh`` metres higher (towards the camera)."""
        return Plane(self.normal, self.offset - float(dh))


def _check_points(points, name: str = "points", minimum: int = 3) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3 or p.dtype.kind not in "uif":
        raise ValueError(f"{name} must be a real (N, 3) array, got shape {p.shape} and dtype {p.dtype}")
    if p.shape[0] < minimum:
        raise ValueError(f"{name} must hold at least {minimum} points, got {p.shape[0]}")
    p = p.astype(np.float64, copy=False)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite (no NaN or infinity)")
    return p


def _check_plane(plane) -> Plane:
    try:
        normal, offset = plane
        n = np.asarray(normal, dtype=np.float64)
        offset = float(offset)
    except (TypeError, ValueError):
        raise ValueError(f"plane must be a Plane or a (normal (3,), offset) pair, got {plane!r}") from None
    unit = n.shape == (3,) and bool(np.all(np.isfinite(n))) and abs(np.linalg.norm(n) - 1.0) <= 1e-6
    if not (unit and math.isfinite(offset)):
        raise ValueError(f"plane must have a finite unit normal (3,) and a finite offset, got {plane!r}")
    return Plane(n, offset)


def _least_squares_plane(p: np.ndarray) -> Plane:
    """Total least squares: the plane through the centroid normal to the direction of least variance."""
    centroid = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - centroid, full_matrices=False)
    if s[1] <= 1e-9 * max(s[0], 1e-300):
        raise ValueError("points are (nearly) collinear: they do not define a plane")
    n = vt[2]
    offset = -float(n @ centroid)
    if offset < 0 or (offset == 0 and n[2] > 0):  # turn the normal towards the camera at the origin
        n, offset = -n, -offset
    return Plane(n, offset)


def fit_plane(points, *, threshold: float = 2.5, min_residual: float = 1e-4, max_iterations: int = 20) -> Plane:
    """Robust plane through ``points`` (N, 3) m: least squares with iterative outlier trimming.

    Each round fits the total-least-squares plane to the current inliers, then keeps the points whose distance
    to it is at most ``threshold`` robust standard deviations (1.4826 x the median absolute residual of the
    inliers, but at least ``min_residual`` m, so that noise-free data does not trim itself away). It stops when
    the inlier set no longer changes or after ``max_iterations`` rounds. Points off the plane (a mound on the
    sand, the floor beside a box) are rejected as long as they are fewer than the points on it.

    Returns the ``Plane`` with its unit normal towards the camera (the origin of the points' frame).
    """
    p = _check_points(points)
    if not (_is_real(threshold) and math.isfinite(threshold) and threshold > 0):
        raise ValueError(f"threshold must be a finite number > 0 (robust standard deviations), got {threshold!r}")
    if not (_is_real(min_residual) and math.isfinite(min_residual) and min_residual >= 0):
        raise ValueError(f"min_residual must be a finite number >= 0 (m), got {min_residual!r}")
    if not (isinstance(max_iterations, int) and 1 <= max_iterations <= 1000):
        raise ValueError(f"max_iterations must be an integer in [1, 1000], got {max_iterations!r}")
    inliers = np.ones(len(p), dtype=bool)
    plane = _least_squares_plane(p)
    for _ in range(max_iterations):
        r = np.abs(plane.height(p))
        sigma = 1.4826 * float(np.median(r[inliers]))
        keep = r <= max(threshold * sigma, min_residual)
        if keep.sum() < 3:
            break
        if np.array_equal(keep, inliers):
            break
        inliers = keep
        plane = _least_squares_plane(p[inliers])
    return plane


def plane_axes(plane) -> tuple[np.ndarray, np.ndarray]:
    """The plane's right-handed 2D frame: unit ``x_axis`` (the camera's x axis, or its y axis when the plane is
    nearly edge-on to x, projected onto the plane) and ``y_axis = normal x x_axis``, both (3,) in the camera
    frame."""
    normal, _ = _check_plane(plane)
    ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x_axis = ref - (ref @ normal) * normal
    x_axis /= np.linalg.norm(x_axis)
    return x_axis, np.cross(normal, x_axis)


# ---- height map -----------------------------------------------------------------------------------------
class HeightMap(NamedTuple):
    """A height map and where it lies. Unpacks as ``(heights, origin)``."""

    heights: np.ndarray
    """(H, W) float64 heights (m) above the plane; cell [i, j] covers ``origin + (j, j + 1) cell_size x_axis +
    (i, i + 1) cell_size y_axis`` (see ``plane_axes``)."""
    origin: np.ndarray
    """(3,) camera-frame point (m) on the plane at the outer corner of cell [0, 0]."""


def fill_from_nearest(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill the invalid cells ring by ring inwards from the valid ones: each takes the mean of its already
    filled 8-neighbours, so a hole gets (a blend of) the values of its nearest valid cells."""
    values = np.where(valid, values, 0.0)
    valid = valid.copy()
    rows, cols = values.shape
    while not valid.all():
        v = np.pad(np.where(valid, values, 0.0), 1)
        m = np.pad(valid.astype(np.float64), 1)
        total = np.zeros_like(values)
        count = np.zeros_like(values)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr or dc:
                    total += v[1 + dr:1 + dr + rows, 1 + dc:1 + dc + cols]
                    count += m[1 + dr:1 + dr + rows, 1 + dc:1 + dc + cols]
        ring = ~valid & (count > 0)
        values[ring] = total[ring] / count[ring]
        valid |= ring
    return values


def height_map(points, plane, cell_size: float, *, fill_holes: bool = True) -> HeightMap:
    """Grid the heights of ``points`` (N, 3) m above ``plane`` on square cells of ``cell_size`` m.

    Each point is projected orthographically onto the plane (along its normal) into the plane's 2D frame
    (``plane_axes``); a cell's height is the mean height of the points that fall into it. The grid is aligned
    to whole multiples of ``cell_size`` in that frame and just covers the points. Cells that no point falls
    into are filled from their nearest filled cells when ``fill_holes`` (else they are NaN).

    Returns ``HeightMap(heights, origin)``: (H, W) float64 heights (m) and the (3,) camera-frame corner of cell
    [0, 0].
    """
    p = _check_points(points, minimum=1)
    plane = _check_plane(plane)
    if not (_is_real(cell_size) and math.isfinite(cell_size) and cell_size > 0):
        raise ValueError(f"cell_size must be a finite number > 0 (m), got {cell_size!r}")
    x_axis, y_axis = plane_axes(plane)
    h = plane.height(p)
    col = np.floor(p @ x_axis / cell_size).astype(np.int64)
    row = np.floor(p @ y_axis / cell_size).astype(np.int64)
    col0, row0 = int(col.min()), int(row.min())
    shape = (int(row.max()) - row0 + 1, int(col.max()) - col0 + 1)
    if shape[0] * shape[1] > 1 << 26:
        raise ValueError(f"cell_size {cell_size!r} m makes a grid of {shape} cells: too fine for these points")
    flat = (row - row0) * shape[1] + (col - col0)
    count = np.bincount(flat, minlength=shape[0] * shape[1]).reshape(shape)
    total = np.bincount(flat, weights=h, minlength=shape[0] * shape[1]).reshape(shape)
    valid = count > 0
    heights = np.divide(total, count, out=np.full(shape, np.nan), where=valid)
    if fill_holes:
        heights = fill_from_nearest(heights, valid)
    origin = (col0 * x_axis + row0 * y_axis) * cell_size - plane.offset * plane.normal
    return HeightMap(heights, origin)


# ---- sandbox --------------------------------------------------------------------------------------------
def sand_points(depth_mm, intrinsics: Intrinsics, roi, max_relief: float) -> tuple[np.ndarray, Plane]:
    """The depth frame's points within ``max_relief`` m of its robust base plane (floor and room cut away), and
    that plane; a ValueError where fewer than 3 remain."""
    points = depth_to_points(depth_mm, intrinsics, roi)
    plane = fit_plane(points)
    points = points[np.abs(plane.height(points)) <= max_relief]
    if len(points) < 3:
        raise ValueError(f"depth_mm has fewer than 3 readings within max_relief = {max_relief} m of the sand's plane")
    return points, plane


def sandbox_height_map(depth_mm, intrinsics: Intrinsics = Intrinsics.kinect_v2(), roi=(80, 390, 80, 470),
                       cell_size: float = 0.01, *, max_relief: float = 0.15, base_percentile: float = 1.0
                       ) -> np.ndarray:
    """Soil heights (m) of a sandbox seen from above by a depth camera, ready for ``SoilSim.set_heights``.

    ``depth_mm``: the depth frame (mm along the optical axis, 0 = no reading); ``intrinsics``: the camera's
    (by default ``Intrinsics.kinect_v2()``); ``roi``: the pixels of the box (row0, row1, col0, col1); ``cell_size``:
    the grid's cell edge (m).

    The base plane. The camera's pose is unknown and the box's floor is hidden under the sand, so the base is
    estimated from the sand itself: a robust plane is fitted to every point of the ROI (``fit_plane``; the floor
    and room that the ROI catches beside the box lie far off it and are trimmed away), i.e. the plane of the
    sand's mean surface, which is taken to be parallel to the box's floor. Points more than ``max_relief`` m off
    that plane (the floor about 0.8 m below a Kinect sandbox, hands, the camera's stand) are dropped; the rest
    are gridded by ``height_map``; then the plane is lowered so that the ``base_percentile`` percentile of the
    cells is at height 0: the lowest sand (and not a single noisy cell) is the base. Heights are thus relative:
    0 is the lowest sand, not the box's floor. The box's walls inside the ROI stay in the map as a raised rim.

    Returns an (H, W) float64 array (m), rows along the plane's y axis and columns along its x axis (see the
    module's docstring: row 0 is at the bottom of the image).
    """
    if not (_is_real(max_relief) and math.isfinite(max_relief) and max_relief > 0):
        raise ValueError(f"max_relief must be a finite number > 0 (m), got {max_relief!r}")
    if not (_is_real(base_percentile) and 0 <= base_percentile <= 100):
        raise ValueError(f"base_percentile must be a number in [0, 100], got {base_percentile!r}")
    points, plane = sand_points(depth_mm, intrinsics, roi, max_relief)
    heights, _ = height_map(points, plane, cell_size)
    return heights - np.percentile(heights, base_percentile)
