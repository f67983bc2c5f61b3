"""Depth image -> points -> plane -> height map, on synthetic frames whose answer is known exactly.

A tilted plane carrying a Gaussian bump is ray-cast through known pinhole intrinsics into a uint16 depth image
(whole millimetres, as a Kinect gives), and the pipeline must give back the plane and the bump's heights within
tolerances derived from the depth quantum and the cell size.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agpnet_taichi.hardware.perception import (
    HeightMap,
    Intrinsics,
    Plane,
    depth_to_points,
    fit_plane,
    height_map,
    plane_axes,
    sandbox_height_map,
)

K = Intrinsics.kinect_v2()
IMAGE = (424, 512)
CELL = 0.01
DEPTH_QUANTUM = 1e-3
"""The depth image holds whole millimetres."""


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _tilted_normal(tilt_deg: float, axis) -> np.ndarray:
    """(0, 0, -1), the normal of a plane facing a camera that looks straight at it, turned by ``tilt_deg``
    about ``axis`` (Rodrigues)."""
    k, v, t = _unit(axis), np.array([0.0, 0.0, -1.0]), math.radians(tilt_deg)
    return v * math.cos(t) + np.cross(k, v) * math.sin(t) + k * (k @ v) * (1 - math.cos(t))


class Scene:
    """The plane ``normal . p + offset = 0`` (normal towards the camera) with a rotationally symmetric Gaussian
    bump of ``amplitude`` and ``sigma`` (m) on it, centred on the plane point that pixel ``bump_pixel`` sees."""

    def __init__(self, normal, offset, amplitude=0.06, sigma=0.08, bump_pixel=(150, 300)):
        self.normal, self.offset = _unit(normal), float(offset)
        self.amplitude, self.sigma = amplitude, sigma
        ray = self.ray(*bump_pixel)
        self.bump_centre = ray * (-self.offset / (self.normal @ ray))

    @staticmethod
    def ray(row, col) -> np.ndarray:
        return np.stack([(np.asarray(col) - K.cx) / K.fx, (np.asarray(row) - K.cy) / K.fy,
                         np.ones(np.broadcast(row, col).shape)], axis=-1)

    def height(self, points) -> np.ndarray:
        """The surface's height (m) above the plane at the plane foot of ``points`` (..., 3)."""
        p = np.asarray(points, dtype=np.float64)
        foot = p - (p @ self.normal + self.offset)[..., None] * self.normal
        r2 = np.sum((foot - self.bump_centre) ** 2, axis=-1)
        return self.amplitude * np.exp(-r2 / (2 * self.sigma**2))

    def render(self) -> np.ndarray:
        """The uint16 depth image (mm along the optical axis): each pixel's ray meets the surface where
        n . (z r) + offset = bump height there; solved by fixed-point iteration on z (the bump is gentle)."""
        rows, cols = np.mgrid[0:IMAGE[0], 0:IMAGE[1]]
        r = self.ray(rows, cols)
        nr = r @ self.normal
        z = -self.offset / nr
        for _ in range(60):
            z = (self.height(z[..., None] * r) - self.offset) / nr
        return np.rint(z / DEPTH_QUANTUM).astype(np.uint16)

    @property
    def max_slope(self) -> float:
        """Steepest slope of the bump (at r = sigma)."""
        return self.amplitude / self.sigma * math.exp(-0.5)

    @property
    def max_curvature(self) -> float:
        """Largest |second derivative| of the bump (at its peak)."""
        return self.amplitude / self.sigma**2


NORMAL = _tilted_normal(12.0, (1.0, 2.0, 0.0))
SCENE = Scene(NORMAL, offset=1.2)


@pytest.fixture(scope="module")
def depth():
    return SCENE.render()


@pytest.fixture(scope="module")
def points(depth):
    return depth_to_points(depth, K)


def _angle_deg(a, b) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


# ---- depth_to_points ------------------------------------------------------------------------------------
def test_depth_to_points_back_projects_through_the_pinhole():
    k = Intrinsics(fx=360.0, fy=372.0, cx=250.5, cy=205.0)  # distinct values, so that no two can be swapped
    d = np.zeros(IMAGE, np.uint16)
    d[10, 400] = 1500
    d[205, 250] = 1000
    p = depth_to_points(d, k)
    assert p.shape == (2, 3) and p.dtype == np.float64
    np.testing.assert_allclose(p[0], [(400 - 250.5) * 1.5 / 360.0, (10 - 205.0) * 1.5 / 372.0, 1.5])
    np.testing.assert_allclose(p[1], [-0.5 / 360.0, 0.0, 1.0])


def test_depth_to_points_roi_keeps_full_image_pixel_coordinates(depth):
    roi = (100, 300, 50, 420)
    full = depth_to_points(depth, K).reshape(IMAGE[0], IMAGE[1], 3)
    np.testing.assert_array_equal(depth_to_points(depth, K, roi), full[100:300, 50:420].reshape(-1, 3))


def test_depth_to_points_drops_zero_readings(depth):
    d = depth.copy()
    d[::7, ::3] = 0
    assert len(depth_to_points(d, K)) == np.count_nonzero(d)


# ---- fit_plane --------------------------------------------------------------------------------------------
def test_fit_plane_recovers_the_tilted_plane_under_the_bump(points):
    plane = fit_plane(points)
    assert isinstance(plane, Plane)
    assert abs(np.linalg.norm(plane.normal) - 1) < 1e-12
    assert plane.normal @ NORMAL > 0, "normal must point towards the camera"
    # 217k points with 1 mm quantization over a ~1.8 m wide plane pin the tilt to far better than 0.02 deg
    # and the offset to a fraction of the quantum; the bump's low tails are the only bias.
    assert _angle_deg(plane.normal, NORMAL) < 0.02
    assert abs(plane.offset - SCENE.offset) < 0.25 * DEPTH_QUANTUM


def test_fit_plane_rejects_outliers_and_orients_towards_camera():
    rng = np.random.default_rng(7)
    n = _tilted_normal(25.0, (0.3, -1.0, 0.0))
    x_axis, y_axis = plane_axes(Plane(n, 2.0))
    uv = rng.uniform(-1, 1, (4000, 2))
    on = uv @ np.stack([x_axis, y_axis]) - 2.0 * n + rng.normal(0, 1e-3, (4000, 1)) * n
    off = rng.uniform(-1, 1, (1500, 3)) + [0, 0, 3.0]  # 27 % clutter, far off the plane
    plane = fit_plane(np.concatenate([on, off])[rng.permutation(5500)])
    assert _angle_deg(plane.normal, n) < 0.2 and plane.normal @ n > 0
    assert abs(plane.offset - 2.0) < 1e-3
    # whatever sign the SVD gives, the normal faces the camera at the origin: the camera is above the plane
    clean = fit_plane(on)
    assert clean.offset > 0 and clean.normal @ n > 0


# ---- height_map ---------------------------------------------------------------------------------------------
def _cell_centres(hm: HeightMap, plane: Plane) -> np.ndarray:
    x_axis, y_axis = plane_axes(plane)
    rows, cols = np.mgrid[0:hm.heights.shape[0], 0:hm.heights.shape[1]]
    return hm.origin + ((cols + 0.5) * CELL)[..., None] * x_axis + ((rows + 0.5) * CELL)[..., None] * y_axis


def _tolerance(points) -> float:
    """Worst error of a cell's mean height against the true height at the cell's centre:

    * depth quantization: z is off by at most half a quantum along the ray, so the height by at most
      0.5 mm * |ray| (|ray| = |r| / r_z, largest at the image corners);
    * first order: the points of a cell sample it on a lattice of about one pixel's footprint s, so their
      centroid is within s / sqrt(2) of the cell's centre, which shifts the mean by slope * s / sqrt(2);
    * second order: the mean of a curved surface over the cell differs from its centre value by at most
      curvature * (cell diagonal / 2)^2 / 2 = curvature * cell^2 / 4;
    * the fitted plane's own offset error (asserted above to be under a quarter quantum).
    """
    corner_ray = float(np.linalg.norm(Scene.ray(0, 0)))
    footprint = corner_ray * points[:, 2].max() / K.fx
    return (0.5 * DEPTH_QUANTUM * corner_ray + SCENE.max_slope * footprint / math.sqrt(2)
            + SCENE.max_curvature * CELL**2 / 4 + 0.25 * DEPTH_QUANTUM)


def test_height_map_round_trips_the_bump(points):
    plane = fit_plane(points)
    hm = height_map(points, plane, CELL)
    h = hm.heights
    assert h.dtype == np.float64 and np.all(np.isfinite(h))
    centres = _cell_centres(hm, plane)
    np.testing.assert_allclose(plane.height(centres), 0.0, atol=1e-12)  # the grid lies in the plane
    truth = SCENE.height(centres)
    # the grid is a rectangle in the plane; the image's footprint on a tilted plane is not, and the cells
    # outside it are hole-filled from the border: compare only cells that points fall into
    x_axis, y_axis = plane_axes(plane)
    col = np.clip(np.floor((points - hm.origin) @ x_axis / CELL).astype(int), 0, h.shape[1] - 1)
    row = np.clip(np.floor((points - hm.origin) @ y_axis / CELL).astype(int), 0, h.shape[0] - 1)
    seen = np.zeros(h.shape, bool)
    seen[row, col] = True
    tol = _tolerance(points)
    assert 0.0015 < tol < 0.004  # the bound itself: a few percent of the 60 mm bump
    assert np.max(np.abs(h - truth)[seen]) < tol
    # the peak: its height, and where it is (the cell nearest the bump's centre)
    assert abs(h.max() - SCENE.amplitude) < tol
    peak = np.unravel_index(np.argmax(h), h.shape)
    nearest = np.unravel_index(np.argmin(np.sum((centres - SCENE.bump_centre) ** 2, axis=-1)), h.shape)
    assert max(abs(peak[0] - nearest[0]), abs(peak[1] - nearest[1])) <= 1
    # the bump's volume, 2 pi sigma^2 A (1 - exp(-8)), from the cells within 4 sigma of its centre: there the
    # quantization errors average out, and the plane's offset error (bias from the bump's tails) weighs little
    near = np.sum((centres - SCENE.bump_centre) ** 2, axis=-1) <= (4 * SCENE.sigma) ** 2
    assert seen[near].all()
    volume = h[near].sum() * CELL**2
    assert volume == pytest.approx(2 * math.pi * SCENE.sigma**2 * SCENE.amplitude * (1 - math.exp(-8)), rel=0.01)


def test_height_map_rows_run_up_the_image(points):
    """Right-handed frame with the normal up: the image's top (small rows) maps to the map's large rows."""
    plane = fit_plane(points)
    h = height_map(points, plane, CELL).heights
    peak_row, peak_col = np.unravel_index(np.argmax(h), h.shape)
    assert peak_row > h.shape[0] / 2  # the bump sits at image row 150 of 424 (upper half)
    assert peak_col > h.shape[1] / 2  # and image column 300 of 512 (right half)


def test_height_map_fills_holes_from_nearest_cells():
    g = np.stack(np.meshgrid(np.arange(40) * 0.0025, np.arange(40) * 0.0025), -1).reshape(-1, 2)
    z = np.where(g[:, 0] < 0.05, 0.01, 0.03)
    keep = (g[:, 0] < 0.03) | (g[:, 0] >= 0.07)  # a 4 cm gap across the middle
    pts = np.column_stack([g[keep], 1.0 - z[keep]])
    plane = Plane(np.array([0.0, 0.0, -1.0]), 1.0)
    h = height_map(pts, plane, 0.01).heights
    np.testing.assert_allclose(h[:, :3], 0.01, atol=1e-9)
    np.testing.assert_allclose(h[:, 3], 0.01, atol=1e-9)  # nearest filled column: the 0.01 side
    np.testing.assert_allclose(h[:, 6:], 0.03, atol=1e-9)
    holes = height_map(pts, plane, 0.01, fill_holes=False).heights
    assert np.isnan(holes[:, 3:7]).all() and not np.isnan(holes[:, :3]).any()


def test_height_map_of_a_bare_plane_is_flat_within_quantization():
    scene = Scene(NORMAL, offset=1.2, amplitude=0.0)
    pts = depth_to_points(scene.render(), K)
    h = height_map(pts, fit_plane(pts), CELL).heights
    assert np.max(np.abs(h)) < 0.5 * DEPTH_QUANTUM * float(np.linalg.norm(Scene.ray(0, 0))) + 0.25 * DEPTH_QUANTUM


# ---- sandbox_height_map -------------------------------------------------------------------------------------
def test_sandbox_height_map_bases_at_the_low_percentile(depth):
    h = sandbox_height_map(depth, K, roi=(0, IMAGE[0], 0, IMAGE[1]), cell_size=CELL)
    assert np.percentile(h, 1.0) == pytest.approx(0.0, abs=1e-12)
    assert np.percentile(h, 99.99) - np.percentile(h, 1.0) == pytest.approx(SCENE.amplitude, abs=3e-3)


def test_sandbox_height_map_drops_points_far_off_the_sand(depth):
    d = depth.copy()
    d[:, :60] = 2000  # a floor 0.8 m below, beside the box
    ref = sandbox_height_map(depth, K, roi=(0, IMAGE[0], 60, IMAGE[1]))
    h = sandbox_height_map(d, K, roi=(0, IMAGE[0], 0, IMAGE[1]))
    assert np.percentile(h, 99) - np.percentile(h, 1) == pytest.approx(np.percentile(ref, 99) - np.percentile(ref, 1),
                                                                       abs=1e-3)


# ---- validation ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("field, value", [("fx", 0.0), ("fy", -365.0), ("fx", float("nan")), ("cx", float("inf"))])
def test_intrinsics_reject_bad_values(field, value):
    kw = dict(fx=365.0, fy=365.0, cx=256.0, cy=208.0) | {field: value}
    with pytest.raises(ValueError, match=field):
        Intrinsics(**kw)


def test_kinect_v2_intrinsics():
    assert Intrinsics.kinect_v2() == Intrinsics(365.0, 365.0, 256.0, 208.0)


@pytest.mark.parametrize("bad", [np.zeros(10, np.uint16), np.zeros((2, 3, 4), np.uint16),
                                 np.ones((4, 4), complex), np.ones((4, 4), bool), np.full((4, 4), -1.0),
                                 np.full((4, 4), np.nan)])
def test_depth_to_points_rejects_bad_depth(bad):
    with pytest.raises(ValueError, match="depth_mm"):
        depth_to_points(bad, K)


def test_all_zero_depth_is_an_error():
    with pytest.raises(ValueError, match="depth_mm.*all zero"):
        depth_to_points(np.zeros(IMAGE, np.uint16), K)
    with pytest.raises(ValueError, match="depth_mm.*all zero"):
        sandbox_height_map(np.zeros(IMAGE, np.uint16))
    d = np.zeros(IMAGE, np.uint16)
    d[0, 0] = 1000
    with pytest.raises(ValueError, match="depth_mm.*all zero.*roi"):
        depth_to_points(d, K, roi=(80, 390, 80, 470))


@pytest.mark.parametrize("roi", [(0, 500, 0, 10), (10, 10, 0, 10), (0, 10, 20, 5), (0, 10, 0), (0.0, 10, 0, 10),
                                 "all"])
def test_depth_to_points_rejects_bad_roi(roi):
    with pytest.raises(ValueError, match="roi"):
        depth_to_points(np.ones(IMAGE, np.uint16), K, roi)


def test_depth_to_points_rejects_non_intrinsics():
    with pytest.raises(ValueError, match="intrinsics"):
        depth_to_points(np.ones(IMAGE, np.uint16), (365, 365, 256, 208))


@pytest.mark.parametrize("bad", [np.zeros((10, 2)), np.zeros((2, 3)), np.full((5, 3), np.nan), np.zeros(3),
                                 np.array([[0, 0, 1], [1, 1, 1], [2, 2, 1], [3, 3, 1]], float)])
def test_fit_plane_rejects_bad_points(bad):
    with pytest.raises(ValueError, match="points"):
        fit_plane(bad)


@pytest.mark.parametrize("kw, name", [({"threshold": 0}, "threshold"), ({"max_iterations": 0}, "max_iterations"),
                                      ({"min_residual": -1.0}, "min_residual")])
def test_fit_plane_rejects_bad_options(points, kw, name):
    with pytest.raises(ValueError, match=name):
        fit_plane(points[:100], **kw)


@pytest.mark.parametrize("cell", [0.0, -0.01, float("nan"), "1cm"])
def test_height_map_rejects_bad_cell_size(points, cell):
    with pytest.raises(ValueError, match="cell_size"):
        height_map(points, fit_plane(points), cell)


@pytest.mark.parametrize("plane", [(np.array([0.0, 0.0, 2.0]), 1.0), (np.zeros(2), 1.0), "plane", (NORMAL, np.nan)])
def test_height_map_rejects_bad_plane(points, plane):
    with pytest.raises(ValueError, match="plane"):
        height_map(points, plane, CELL)


@pytest.mark.parametrize("kw, name", [({"max_relief": 0.0}, "max_relief"),
                                      ({"base_percentile": 101}, "base_percentile"),
                                      ({"cell_size": 0}, "cell_size"), ({"intrinsics": None}, "intrinsics")])
def test_sandbox_height_map_rejects_bad_options(depth, kw, name):
    with pytest.raises(ValueError, match=name):
        sandbox_height_map(depth, **kw)
