"""ArUco localization (``agpnet_taichi.hardware.aruco``) on synthetic camera images.

Each image is rendered for a pinhole camera at a known pose above the prototype's 1.5 m x 1.0 m sandbox: every
marker (its black square and a one-cell white margin) is a plane in the world, so its image is a homography of
the marker's bitmap onto the projected corners (``cv2.projectPoints``). The warp is done at 4x resolution with
nearest-neighbour sampling and box-filtered down (anti-aliased edges), over a smooth random grey texture, and
seeded Gaussian noise (sigma 3 grey levels) is added. ``calibrate`` and ``locate_dozer`` must then recover the
known camera position and the dozer's pose.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from agpnet_taichi.hardware.aruco import (CalibrationError, CameraPose, FixedMarker, MarkerLayout, MarkerNotFound,
                                          calibrate, camera_matrix, locate_dozer, marker_corners, marker_image)
from agpnet_taichi.hardware.perception import Intrinsics

SIZE = (1280, 960)  # (width, height) pixels
INTRINSICS = Intrinsics(fx=800.0, fy=800.0, cx=639.5, cy=479.5)  # ~77 x 62 degrees
LAYOUT = MarkerLayout(dictionary="DICT_4X4_50", marker_size=0.08,
                      fixed=(FixedMarker(0, -0.06, -0.06), FixedMarker(1, 1.56, -0.06, 0.0, 90.0),
                             FixedMarker(2, -0.06, 1.06, 0.0, -30.0)),
                      dozer_id=10, dozer_offset=(-0.05, 0.01), dozer_yaw_deg=0.0)
DOZER_MARKER_Z = 0.12  # the marker on the dozer's roof, 12 cm above the base plane
SS = 4  # supersampling factor of the renderer


def _background(rng: np.random.Generator) -> np.ndarray:
    coarse = rng.uniform(80, 180, size=(24, 32)).astype(np.float32)
    return cv2.resize(coarse, (SIZE[0] * SS, SIZE[1] * SS), interpolation=cv2.INTER_CUBIC)


def _paste_marker(hi: np.ndarray, pose: CameraPose, marker_id: int, centre, yaw: float) -> None:
    """Render marker ``marker_id`` (face up at ``centre``, ``yaw`` rad) into the 4x image ``hi``."""
    bits = marker_image(LAYOUT.dictionary, marker_id, 6)  # 4 x 4 bits and a one-bit black border
    src = np.pad(bits, 1, constant_values=255).astype(np.float32)  # a one-cell white margin: 8 x 8
    world = marker_corners(centre, yaw, LAYOUT.marker_size * 8 / 6)
    uv, _ = cv2.projectPoints(world, pose.rvec, pose.translation, camera_matrix(INTRINSICS), np.zeros(5))
    dst = (uv.reshape(4, 2) + 0.5) * SS - 0.5  # pixel centres at integers, at 4x
    assert np.all(dst > 10) and np.all(dst < np.array(hi.shape[::-1]) - 10), "marker outside the image"
    x0, y0 = np.floor(dst.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(dst.max(axis=0)).astype(int) + 2
    corners = np.array([[-0.5, -0.5], [7.5, -0.5], [7.5, 7.5], [-0.5, 7.5]], dtype=np.float32)
    h = cv2.getPerspectiveTransform(corners, (dst - [x0, y0]).astype(np.float32))
    box = (int(x1 - x0), int(y1 - y0))
    patch = cv2.warpPerspective(src, h, box, flags=cv2.INTER_NEAREST, borderValue=0)
    mask = cv2.warpPerspective(np.ones_like(src), h, box, flags=cv2.INTER_NEAREST, borderValue=0) > 0
    view = hi[y0:y1, x0:x1]
    view[mask] = patch[mask]


def _render(pose: CameraPose, dozer=None, fixed_ids=(0, 1, 2), seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    hi = _background(rng)
    for m in LAYOUT.fixed:
        if m.id in fixed_ids:
            _paste_marker(hi, pose, m.id, (m.x, m.y, m.z), math.radians(m.yaw_deg))
    if dozer is not None:
        x, y, yaw = dozer
        fwd, left = LAYOUT.dozer_offset
        c, s = math.cos(yaw), math.sin(yaw)
        centre = (x + c * fwd - s * left, y + s * fwd + c * left, DOZER_MARKER_Z)
        _paste_marker(hi, pose, LAYOUT.dozer_id, centre, yaw + math.radians(LAYOUT.dozer_yaw_deg))
    img = cv2.resize(hi, SIZE, interpolation=cv2.INTER_AREA)
    img = img + rng.normal(0.0, 3.0, size=img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


POSES = [
    # camera eye (m), where it looks, image-up direction; the dozer's (x, y, yaw)
    ((0.80, 0.45, 1.25), (0.75, 0.50, 0.0), (0.0, 1.0, 0.0), (0.40, 0.30, 0.3)),
    ((0.70, 0.56, 1.30), (0.76, 0.50, 0.0), (0.05, 1.0, 0.0), (1.10, 0.70, -2.0)),
    ((0.90, 0.35, 1.45), (0.74, 0.52, 0.0), (-0.08, 1.0, 0.0), (0.75, 0.50, 2.9)),
]


def _pose(eye, target, up) -> CameraPose:
    return CameraPose.look_at(eye, target, up)


def _yaw_error(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@pytest.mark.parametrize("eye, target, up, dozer", POSES)
def test_calibrate_and_locate(eye, target, up, dozer):
    truth = _pose(eye, target, up)
    tilt = math.degrees(math.acos(-truth.rotation[2, 2]))
    image = _render(truth, dozer, seed=int(1000 * eye[2]))
    pose = calibrate(image, INTRINSICS, LAYOUT)
    position_error = float(np.linalg.norm(pose.position - np.asarray(eye)))
    r = pose.rotation @ truth.rotation.T
    angle_error = math.degrees(math.acos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    print(f"camera at {eye} (tilt {tilt:.1f} deg): position error {position_error * 1e3:.2f} mm, rotation error "
          f"{angle_error:.3f} deg, reprojection {pose.rms_px:.3f} px")
    assert position_error < 0.005
    assert angle_error < 0.2
    assert pose.rms_px < 0.5

    for height in (None, DOZER_MARKER_Z):
        x, y, yaw = locate_dozer(image, INTRINSICS, pose, LAYOUT, marker_height=height)
        error_xy = math.hypot(x - dozer[0], y - dozer[1])
        error_yaw = math.degrees(_yaw_error(yaw, dozer[2]))
        print(f"  dozer at {dozer} (marker height {'measured' if height is None else 'given'}): "
              f"{error_xy * 1e3:.2f} mm, {error_yaw:.3f} deg")
        assert error_xy < (0.004 if height is None else 0.0015)  # the PnP height of one 8 cm marker is the weak part
        assert error_yaw < 1.0
        assert -math.pi <= yaw < math.pi


def test_missing_fixed_marker_is_named():
    truth = _pose(*POSES[0][:3])
    image = _render(truth, POSES[0][3], fixed_ids=(0, 1))
    with pytest.raises(MarkerNotFound, match=r"\[2\] not found") as info:
        calibrate(image, INTRINSICS, LAYOUT)
    assert info.value.missing == (2,) and set(info.value.seen) == {0, 1, 10}
    # two markers still calibrate when asked to (8 corners), less precisely
    pose = calibrate(image, INTRINSICS, LAYOUT, min_markers=2)
    assert np.linalg.norm(pose.position - np.asarray(POSES[0][0])) < 0.02
    blank = _render(truth, None, fixed_ids=())
    with pytest.raises(MarkerNotFound, match=r"\[0, 1, 2\] not found.*seen: none") as info:
        calibrate(blank, INTRINSICS, LAYOUT, min_markers=1)
    assert info.value.missing == (0, 1, 2)


def test_dozer_marker_absent():
    truth = _pose(*POSES[0][:3])
    image = _render(truth, None)
    pose = calibrate(image, INTRINSICS, LAYOUT)
    with pytest.raises(MarkerNotFound, match="dozer's marker 10 is not in the image") as info:
        locate_dozer(image, INTRINSICS, pose, LAYOUT)
    assert info.value.missing == (10,)


def test_wrong_layout_is_refused():
    truth = _pose(*POSES[0][:3])
    image = _render(truth, None)
    moved = MarkerLayout(marker_size=LAYOUT.marker_size, dozer_id=LAYOUT.dozer_id,
                         fixed=(LAYOUT.fixed[0], FixedMarker(1, 1.46, -0.06, 0.0, 90.0), LAYOUT.fixed[2]))
    with pytest.raises(CalibrationError, match="reprojection error"):
        calibrate(image, INTRINSICS, moved)


def test_bad_input():
    truth = _pose(*POSES[0][:3])
    image = _render(truth, POSES[0][3])
    pose = calibrate(image, INTRINSICS, LAYOUT)
    with pytest.raises(ValueError, match="image must be uint8"):
        calibrate(image.astype(np.float32), INTRINSICS, LAYOUT)
    with pytest.raises(ValueError, match="image must be"):
        calibrate(np.zeros((960, 1280, 2), np.uint8), INTRINSICS, LAYOUT)
    with pytest.raises(ValueError, match="image must be a numpy array"):
        locate_dozer(image.tolist(), INTRINSICS, pose, LAYOUT)
    with pytest.raises(ValueError, match="intrinsics"):
        calibrate(image, (800, 800, 640, 480), LAYOUT)
    with pytest.raises(ValueError, match="camera_pose"):
        locate_dozer(image, INTRINSICS, None, LAYOUT)
    with pytest.raises(ValueError, match="layout"):
        calibrate(image, INTRINSICS, "DICT_4X4_50")
    with pytest.raises(ValueError, match="min_markers"):
        calibrate(image, INTRINSICS, LAYOUT, min_markers=4)
    with pytest.raises(ValueError, match="distortion"):
        calibrate(image, INTRINSICS, LAYOUT, distortion=[0.1, 0.2])
    with pytest.raises(ValueError, match="marker_height"):
        locate_dozer(image, INTRINSICS, pose, LAYOUT, marker_height=float("nan"))
    # a BGR frame works like the grey one
    colour = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    assert np.allclose(calibrate(colour, INTRINSICS, LAYOUT).position, pose.position, atol=1e-9)


def test_layout_validation():
    with pytest.raises(ValueError, match="dictionary"):
        MarkerLayout(dictionary="DICT_NOPE")
    with pytest.raises(ValueError, match="distinct"):
        MarkerLayout(dozer_id=1)
    with pytest.raises(ValueError, match="< 50"):
        MarkerLayout(dozer_id=50)
    with pytest.raises(ValueError, match="marker_size"):
        MarkerLayout(marker_size=0)
    with pytest.raises(ValueError, match="FixedMarker.x"):
        FixedMarker(0, float("inf"), 0.0)
    with pytest.raises(ValueError, match="dozer_offset"):
        MarkerLayout(dozer_offset=(0.1,))
    with pytest.raises(ValueError, match="rotation"):
        CameraPose(np.eye(3) * 2, np.zeros(3))


def test_camera_pose_round_trip():
    pose = _pose(*POSES[1][:3])
    p = np.array([[0.3, 0.2, 0.05], [1.2, 0.9, 0.0]])
    assert np.allclose(pose.to_world(pose.to_camera(p)), p)
    assert np.allclose(pose.to_camera(pose.position), 0.0, atol=1e-12)
    again = CameraPose.from_rvec(pose.rvec, pose.translation.reshape(1, 3))
    assert np.allclose(again.rotation, pose.rotation) and np.allclose(again.translation, pose.translation)
