"""Depth frames to a height map (``agpnet_taichi.hardware.depth``).

Synthetic scene: two Gaussian piles on a flat base in the prototype's 1.5 m x 1.0 m sandbox, seen by a Kinect v2
-like pinhole camera (512 x 424 px, fx = fy = 365 px) 1.2 m above it, tilted a few degrees. The depth image is
ray-cast exactly: every pixel's ray is intersected with the height field by bisection (the rays are steeper than
the piles' steepest flank, 22 degrees, so each ray meets the surface once), its camera z is the depth. Then
Kinect-like damage: Gaussian noise (sigma 2 mm), rounding to whole mm (uint16), 3 % of the pixels dropped at
random and a 20 x 20 pixel block of zeros (a shadow). The truth a cell is compared with is the mean of the
surface over the cell (4 x 4 samples).

Real frames: the two Kinect v2 frames of ``../shared/data/real_sandbox`` (see its README), without ArUco
calibration, through the base-plane path.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agpnet_taichi.hardware.aruco import CameraPose
from agpnet_taichi.hardware.depth import DepthFrameError, fill_holes, project_depth, rasterize, temporal_median
from agpnet_taichi.hardware.perception import Intrinsics, sandbox_height_map
from agpnet_taichi.sim.config import SimConfig

KINECT = Intrinsics.kinect_v2()
IMAGE = (424, 512)
CONFIG = SimConfig(shape=(100, 150), cell_size=0.01)  # the prototype's sandbox grid
PILES = ((0.60, 0.45, 0.08, 0.12), (1.10, 0.70, 0.04, 0.08))  # x, y, amplitude, sigma (m)
TRUE_VOLUME = sum(2 * math.pi * a * s * s for _, _, a, s in PILES)  # 8.85 litres (the tails outside are < 1e-6)
NOISE_MM = 2.0
POSE = CameraPose.look_at((0.80, 0.42, 1.20), (0.75, 0.50, 0.0), (0.03, 1.0, 0.0))  # tilted ~5 degrees


def _terrain(x, y):
    h = np.zeros(np.broadcast(x, y).shape)
    for x0, y0, a, s in PILES:
        h += a * np.exp(-((x - x0) ** 2 + (y - y0) ** 2) / (2 * s * s))
    return h


def _cell_truth(config: SimConfig) -> np.ndarray:
    rows, cols = config.shape
    dx = config.cell_size
    sub = (np.arange(4) + 0.5) / 4
    x = (np.arange(cols)[:, None] + sub[None, :]).reshape(-1) * dx
    y = (np.arange(rows)[:, None] + sub[None, :]).reshape(-1) * dx
    h = _terrain(x[None, :], y[:, None])
    return h.reshape(rows, 4, cols, 4).mean(axis=(1, 3))


def _ray_cast(pose: CameraPose) -> np.ndarray:
    """Exact depth (mm, float) of the height field along every pixel's ray."""
    v, u = np.mgrid[0:IMAGE[0], 0:IMAGE[1]].astype(np.float64)
    d_cam = np.stack([(u - KINECT.cx) / KINECT.fx, (v - KINECT.cy) / KINECT.fy, np.ones_like(u)], axis=-1)
    d = d_cam @ pose.rotation  # world directions; the point eye + t d has camera depth t
    eye = pose.position
    top = max(a for _, _, a, _ in PILES) * 1.5 + 0.01
    lo = (eye[2] - top) / -d[..., 2]  # above every pile
    hi = (eye[2] + 0.01) / -d[..., 2]  # below the base
    for _ in range(40):  # bisection to well below a micrometre
        mid = 0.5 * (lo + hi)
        p = eye + mid[..., None] * d
        above = p[..., 2] > _terrain(p[..., 0], p[..., 1])
        lo = np.where(above, mid, lo)
        hi = np.where(above, hi, mid)
    return 500.0 * (lo + hi)


@pytest.fixture(scope="module")
def clean_depth():
    return _ray_cast(POSE)


def _damaged(depth: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noisy = np.rint(depth + rng.normal(0.0, NOISE_MM, depth.shape))
    noisy[rng.random(depth.shape) < 0.03] = 0
    noisy[250:270, 150:170] = 0  # a shadow at the big pile's foot
    return noisy.astype(np.uint16)


def _rmse(a, b) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def test_ray_cast_is_exact(clean_depth):
    # the synthetic depth is what the camera sees: back-projected points lie on the terrain
    res = project_depth(clean_depth, KINECT, CONFIG, POSE)
    assert res.coverage == 1.0
    assert _rmse(res.heights, _cell_truth(CONFIG)) < 3e-4


def test_height_map_of_a_noisy_frame(clean_depth):
    truth = _cell_truth(CONFIG)
    res = project_depth(_damaged(clean_depth, 1), KINECT, CONFIG, POSE)
    assert res.heights.shape == CONFIG.shape and res.heights.dtype == np.float64
    assert np.all(np.isfinite(res.heights))
    rmse = _rmse(res.heights, truth)
    rmse_seen = _rmse(res.heights[res.observed], truth[res.observed])
    volume = float(res.heights.sum()) * CONFIG.cell_size ** 2
    print(f"one frame: coverage {100 * res.coverage:.1f} %, height RMSE {rmse * 1e3:.2f} mm "
          f"({rmse_seen * 1e3:.2f} mm over the measured cells), volume {volume * 1e3:.3f} L of "
          f"{TRUE_VOLUME * 1e3:.3f} L ({100 * (volume / TRUE_VOLUME - 1):+.2f} %)")
    # ~9 pixels fall in a 1 cm cell (3.3 mm footprint at 1.2 m), so 2 mm of noise (and 0.3 mm of rounding)
    # averages to ~0.7 mm per cell; the cells in the shadow are filled from their neighbours on the pile's flank
    assert 0.9 < res.coverage < 1.0
    assert rmse_seen < 1.2e-3
    assert rmse < 2.0e-3
    assert abs(volume - TRUE_VOLUME) < 0.01 * TRUE_VOLUME


def test_temporal_median_beats_one_frame(clean_depth):
    truth = _cell_truth(CONFIG)
    frames = np.stack([_damaged(clean_depth, 10 + k) for k in range(8)])
    one = project_depth(frames[0], KINECT, CONFIG, POSE)
    many = project_depth(frames, KINECT, CONFIG, POSE)
    seen = one.observed & many.observed
    e1, e8 = _rmse(one.heights[seen], truth[seen]), _rmse(many.heights[seen], truth[seen])
    print(f"measured cells: one frame {e1 * 1e3:.2f} mm, median of 8 frames {e8 * 1e3:.2f} mm")
    # the median of 8 means (efficiency ~0.7) cuts the noise by ~sqrt(8 x 0.7) = 2.4; what stays is the
    # sampling of the surface within each cell, the same in every frame
    assert e8 < 0.6 * e1
    # the random dropouts differ between frames: only the fixed shadow stays unseen
    assert many.coverage >= one.coverage
    # a list of frames is the same as a stack
    again = project_depth(list(frames), KINECT, CONFIG, POSE)
    assert np.array_equal(again.heights, many.heights)


def test_base_plane_without_calibration(clean_depth):
    res = project_depth(_damaged(clean_depth, 2), KINECT, CONFIG)
    truth_up = POSE.rotation[:, 2]  # world +z in camera coordinates
    tilt_error = math.degrees(math.acos(np.clip(res.camera_pose.rotation[:, 2] @ truth_up, -1, 1)))
    height_error = res.camera_pose.position[2] - POSE.position[2]
    # the frame it found differs from the true one by a turn about z and a shift (it centres the grid on the
    # sand it sees); the truth at its cells is the terrain where their centres lie in the true world
    rows, cols = CONFIG.shape
    i, j = np.mgrid[0:rows, 0:cols]
    centres = np.stack([(j + 0.5) * CONFIG.cell_size, (i + 0.5) * CONFIG.cell_size, np.zeros(i.shape)], axis=-1)
    true_xyz = POSE.to_world(res.camera_pose.to_camera(centres))
    truth = _terrain(true_xyz[..., 0], true_xyz[..., 1]) - true_xyz[..., 2]  # less the found plane's height
    rmse = _rmse(res.heights, truth)
    volume_error = float((res.heights - truth).sum()) / float(truth.sum())
    print(f"base plane: normal off by {tilt_error:.3f} deg, camera height off by {height_error * 1e3:.2f} mm, "
          f"height RMSE {rmse * 1e3:.2f} mm, volume {100 * volume_error:+.2f} %")
    assert tilt_error < 0.2  # 15000 cells of flat base pin the plane down
    assert abs(height_error) < 0.001  # the piles' tails and the trimming's asymmetry lift the plane ~0.3 mm
    assert rmse < 2.0e-3  # as with the true pose
    assert abs(volume_error) < 0.01
    # the pose it found, given back, reproduces the same map
    again = project_depth(_damaged(clean_depth, 2), KINECT, CONFIG, res.camera_pose)
    assert np.allclose(again.heights, res.heights)
    shifted = project_depth(_damaged(clean_depth, 2), KINECT, CONFIG, base_percentile=1.0)
    assert np.percentile(shifted.heights, 1.0) == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(shifted.camera_pose.position[2], res.camera_pose.position[2] - np.percentile(res.heights, 1))


def test_refusals(clean_depth):
    zeros = np.zeros(IMAGE, np.uint16)
    with pytest.raises(DepthFrameError, match="depth frame 0 has 0 valid"):
        project_depth(zeros, KINECT, CONFIG, POSE)
    with pytest.raises(DepthFrameError, match="depth frame 0 has 0 valid"):
        project_depth(zeros, KINECT, CONFIG)  # no base plane is estimated from nothing
    frames = [_damaged(clean_depth, k) for k in range(3)]
    frames[2] = np.where(np.arange(IMAGE[1]) < 1, frames[2], 0).astype(np.uint16)  # a nearly covered lens
    with pytest.raises(DepthFrameError, match=r"depth frame 2 has \d+ valid"):
        project_depth(frames, KINECT, CONFIG, POSE)
    with pytest.raises(DepthFrameError, match="of the grid's"):
        project_depth(frames[0], KINECT, CONFIG, POSE, origin=(5.0, 5.0))  # a grid off the sandbox
    assert isinstance(DepthFrameError("x"), ValueError)


def test_bad_input(clean_depth):
    frame = _damaged(clean_depth, 3)
    for frames in (frame[0], np.zeros((2, 2, 2, 2)), [], "depth"):
        with pytest.raises(ValueError, match="frames must be"):
            project_depth(frames, KINECT, CONFIG, POSE)
    with pytest.raises(ValueError, match="same shape"):
        project_depth([frame, frame[:-1]], KINECT, CONFIG, POSE)
    with pytest.raises(ValueError, match="config"):
        project_depth(frame, KINECT, (100, 150), POSE)
    with pytest.raises(ValueError, match="camera_pose"):
        project_depth(frame, KINECT, CONFIG, np.eye(4))
    with pytest.raises(ValueError, match="intrinsics"):
        project_depth(frame, (365, 365, 256, 208), CONFIG, POSE)
    with pytest.raises(ValueError, match="roi"):
        project_depth(frame, KINECT, CONFIG, POSE, roi=(0, 1000, 0, 10))
    with pytest.raises(ValueError, match="origin"):
        project_depth(frame, KINECT, CONFIG, POSE, origin=(0.0, float("nan")))
    with pytest.raises(ValueError, match="min_coverage"):
        project_depth(frame, KINECT, CONFIG, POSE, min_coverage=0)
    with pytest.raises(ValueError, match="base_percentile"):
        project_depth(frame, KINECT, CONFIG, POSE, base_percentile=1.0)
    with pytest.raises(ValueError, match="depth_mm must be finite and >= 0"):
        project_depth(frame.astype(np.float64) - 5000, KINECT, CONFIG, POSE, min_valid_pixels=3)


def test_steps():
    config = SimConfig(shape=(3, 4), cell_size=0.5)
    points = np.array([[0.1, 0.1, 1.0], [0.2, 0.3, 3.0], [1.9, 1.4, 5.0], [2.5, 0.1, 9.0], [-0.1, 0.1, 9.0]])
    mean, count = rasterize(points, config)
    assert count.sum() == 3 and count[0, 0] == 2 and count[2, 3] == 1  # two points fall off the grid
    assert mean[0, 0] == 2.0 and mean[2, 3] == 5.0 and np.isnan(mean[1, 1])
    filled = fill_holes(mean)
    assert np.all(np.isfinite(filled)) and filled[0, 0] == 2.0 and 2.0 <= filled[1, 1] <= 5.0
    with pytest.raises(DepthFrameError, match="nothing to fill"):
        fill_holes(np.full((3, 3), np.nan))
    grids = np.array([[[1.0, np.nan]], [[3.0, np.nan]], [[np.nan, np.nan]]])
    med = temporal_median(grids)
    assert med[0, 0] == 2.0 and np.isnan(med[0, 1])


# ---- the real Kinect v2 frames ---------------------------------------------------------------------------
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real_sandbox"
PILE_ROI = (80, 390, 80, 470)  # the README's box
FLAT_ROI = (110, 375, 110, 445)  # the inside of the box in the flat frame (see tests/test_sandbox.py)
REAL = SimConfig(shape=(90, 115), cell_size=0.01)  # 0.9 m x 1.15 m: inside what both ROIs see of the sand


def _real(name: str) -> np.ndarray:
    path = DATA / f"kinect_v2_depth_{name}.npy"
    if not path.is_file():
        pytest.skip(f"the real Kinect frames ({path.resolve()}) are absent: the shared folder next to the "
                    "repository is not there")
    return np.load(path)


def _relief(h: np.ndarray) -> float:
    lo, hi = np.percentile(h, [1, 99])
    return float(hi - lo)


def _check_real(res, name):
    h = res.heights
    assert h.shape == REAL.shape and np.all(np.isfinite(h)), f"{name}: holes remain"
    assert res.coverage > 0.98, f"{name}: the grid should lie inside the box"
    # the camera ~1.2 m above the sand, looking nearly straight down
    tilt = math.degrees(math.acos(abs(res.camera_pose.rotation[2, 2])))
    assert 1.0 < res.camera_pose.position[2] < 1.4, f"{name}: camera height {res.camera_pose.position[2]:.3f} m"
    assert tilt < 10, f"{name}: camera tilt {tilt:.1f} degrees"
    return tilt


def test_real_frames_holes_filled():
    depth = _real("pile").copy()
    depth[200:230, 250:280] = 0  # a 30 x 30 pixel hole on the mound (about 10 x 10 cells)
    res = project_depth(depth, KINECT, REAL, roi=PILE_ROI)
    _check_real(res, "pile")
    assert (~res.observed).sum() >= 50  # the hole reached the grid
    full = project_depth(_real("pile"), KINECT, REAL, roi=PILE_ROI)
    hole = ~res.observed & full.observed
    error = float(np.sqrt(np.mean((res.heights[hole] - full.heights[hole]) ** 2)))
    print(f"pile with a hole: {hole.sum()} cells filled, RMSE {error * 1e3:.1f} mm against the measured map")
    assert error < 0.015  # filled from the hole's rim: within a cm or so of what the camera saw there


def test_real_flat_frame():
    res = project_depth(_real("flat"), KINECT, REAL, roi=FLAT_ROI)
    tilt = _check_real(res, "flat")
    h = res.heights
    relief = _relief(h)
    print(f"flat: camera {res.camera_pose.position[2]:.3f} m above the base plane, tilt {tilt:.1f} deg; heights "
          f"median {np.median(h) * 1e3:.1f} mm, 5-95 % [{np.percentile(h, 5) * 1e3:.1f}, "
          f"{np.percentile(h, 95) * 1e3:.1f}] mm, relief {relief * 100:.1f} cm")
    # the base plane is the levelled sand: heights near 0, a few cm of ridges (README: about 6 cm)
    assert abs(np.median(h)) < 0.005
    assert np.percentile(h, 95) - np.percentile(h, 5) < 0.04
    assert 0.03 <= relief <= 0.09


def test_real_pile_frame():
    res = project_depth(_real("pile"), KINECT, REAL, roi=PILE_ROI)
    tilt = _check_real(res, "pile")
    relief = _relief(res.heights)
    flat = project_depth(_real("flat"), KINECT, REAL, roi=FLAT_ROI)
    reference = _relief(sandbox_height_map(_real("pile"), roi=PILE_ROI, cell_size=0.01))
    print(f"pile: camera {res.camera_pose.position[2]:.3f} m above the base plane, tilt {tilt:.1f} deg; relief "
          f"{relief * 100:.1f} cm (perception.sandbox_height_map: {reference * 100:.1f} cm over the whole ROI)")
    assert 0.07 <= relief <= 0.16  # README: about 11 cm
    assert relief > 1.5 * _relief(flat.heights)
    # the mound is in the middle of the box: the middle third is higher than the border
    rows, cols = REAL.shape
    middle = res.heights[rows // 3:2 * rows // 3, cols // 3:2 * cols // 3]
    assert np.median(middle) > np.median(res.heights) + 0.01
    base = project_depth(_real("pile"), KINECT, REAL, roi=PILE_ROI, base_percentile=1.0)
    assert np.percentile(base.heights, 1) == pytest.approx(0.0, abs=1e-12) and base.heights.min() > -0.03
