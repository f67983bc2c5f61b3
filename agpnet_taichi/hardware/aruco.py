"""ArUco localization for the prototype (paper, section III-C): three fixed markers calibrate the overhead camera
to the world, a fourth marker on the dozer gives its pose.

World frame. Right-handed, metres, z up, the sandbox's base plane at z = 0, x and y as in ``SoilSim`` (x along
the height map's columns, y along its rows; cell [i, j] is centred at ((j + 0.5) dx, (i + 0.5) dx)). A yaw is
measured in the x-y plane from +x towards +y.

Marker frame (OpenCV's convention for a square marker): origin at the marker's centre, x to the right and y up
on the printed marker, z out of its face. A marker lying face up with yaw ``a`` has its x axis along
(cos a, sin a, 0) and its z axis along world +z. Its four corners, in the order ``ArucoDetector`` reports them
(top-left, top-right, bottom-right, bottom-left of the printed marker), are at (-s/2, s/2), (s/2, s/2),
(s/2, -s/2), (-s/2, -s/2) in that frame, ``s`` the side of the black square.

Camera frame: x right (image columns), y down (image rows), z along the optical axis, as ``perception``'s. A
``CameraPose`` maps world points into it: ``p_cam = rotation @ p_world + translation``.

``calibrate`` solves the camera pose from the 12 corners of the three fixed markers (``cv2.solvePnP``: IPPE
when the corners are coplanar, SQPnP otherwise, then a Levenberg-Marquardt refinement) and refuses a frame that
misses markers (``MarkerNotFound`` naming them) or whose fit is poor (``CalibrationError``). ``locate_dozer``
finds the dozer's marker, gets its height from a ``SOLVEPNP_IPPE_SQUARE`` pose (or takes a known height),
intersects its four corners' viewing rays with that horizontal plane and reads the centre and the yaw off the
four world corners; the marker's offset from the dozer's reference point is then taken off.

Works with OpenCV 4.7+ (``cv2.aruco.ArucoDetector``, ``generateImageMarker``) and 5.x; older 4.x releases
fall back to the legacy ``cv2.aruco.detectMarkers`` / ``drawMarker`` functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np

from .perception import Intrinsics

__all__ = [
    "CalibrationError",
    "CameraPose",
    "DozerPose",
    "FixedMarker",
    "MarkerLayout",
    "MarkerNotFound",
    "calibrate",
    "camera_matrix",
    "detect_markers",
    "locate_dozer",
    "marker_corners",
    "marker_image",
]


# ---- errors ---------------------------------------------------------------------------------------------
class MarkerNotFound(LookupError):
    """Markers that the frame should show are not in it. ``missing`` holds their ids, ``seen`` the ids that
    were detected."""

    def __init__(self, message: str, missing: tuple[int, ...] = (), seen: tuple[int, ...] = ()) -> None:
        super().__init__(message)
        self.missing = tuple(missing)
        self.seen = tuple(seen)


class CalibrationError(RuntimeError):
    """The markers were found but the camera pose they give is not trustworthy (a large reprojection error:
    a marker moved, the layout or the intrinsics are wrong, or a marker id appears twice)."""


# ---- small helpers --------------------------------------------------------------------------------------
def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _finite(name: str, value, *, positive: bool = False) -> float:
    if not (_is_real(value) and math.isfinite(value) and (value > 0 or not positive)):
        accepted = "a finite number > 0" if positive else "a finite number"
        raise ValueError(f"{name} must be {accepted}, got {value!r}")
    return float(value)


def _marker_id(name: str, value) -> int:
    if not (isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)) and value >= 0):
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)


def _wrap(angle: float) -> float:
    """An angle (rad) in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_SQUARE = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])
"""A unit marker's corners in its own frame, in ``ArucoDetector``'s order."""


# ---- layout ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FixedMarker:
    """A marker fixed in the world, face up: ``id``, its centre ``(x, y, z)`` (m, world frame) and ``yaw_deg``
    (degrees, its x axis from world +x towards +y)."""

    id: int
    x: float
    y: float
    z: float = 0.0
    yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "id", _marker_id("FixedMarker.id", self.id))
        for name in ("x", "y", "z", "yaw_deg"):
            object.__setattr__(self, name, _finite(f"FixedMarker.{name}", getattr(self, name)))


@dataclass(frozen=True)
class MarkerLayout:
    """Where the markers are. ``dictionary``: the name of an OpenCV predefined dictionary (``"DICT_4X4_50"``);
    ``marker_size``: the side (m) of the black square of every marker, its white margin excluded; ``fixed``:
    the markers fixed in the world (three in the prototype); ``dozer_id``: the id of the marker on the dozer;
    ``dozer_offset``: ``(forward, left)`` (m), where the dozer's marker centre sits from the dozer's reference
    point in the dozer's own frame; ``dozer_yaw_deg``: the marker's x axis from the dozer's forward direction
    (degrees, towards its left)."""

    dictionary: str = "DICT_4X4_50"
    marker_size: float = 0.08
    fixed: tuple[FixedMarker, ...] = field(default_factory=lambda: (
        FixedMarker(0, -0.06, -0.06), FixedMarker(1, 1.56, -0.06), FixedMarker(2, -0.06, 1.06)))
    dozer_id: int = 10
    dozer_offset: tuple[float, float] = (0.0, 0.0)
    dozer_yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.dictionary, str) and self.dictionary.startswith("DICT_")
                and isinstance(getattr(cv2.aruco, self.dictionary, None), int)):
            raise ValueError(f"dictionary must name an OpenCV predefined ArUco dictionary such as 'DICT_4X4_50', "
                             f"got {self.dictionary!r}")
        object.__setattr__(self, "marker_size", _finite("marker_size", self.marker_size, positive=True))
        fixed = tuple(self.fixed) if isinstance(self.fixed, (tuple, list)) else None
        if not fixed or not all(isinstance(m, FixedMarker) for m in fixed):
            raise ValueError(f"fixed must be a non-empty sequence of FixedMarker, got {self.fixed!r}")
        object.__setattr__(self, "fixed", fixed)
        object.__setattr__(self, "dozer_id", _marker_id("dozer_id", self.dozer_id))
        ids = [m.id for m in fixed] + [self.dozer_id]
        if len(set(ids)) != len(ids):
            raise ValueError(f"marker ids must be distinct (fixed ones and dozer_id), got {ids}")
        size = _dictionary(self.dictionary).bytesList.shape[0]
        if max(ids) >= size:
            raise ValueError(f"marker ids must be < {size}, the size of {self.dictionary}, got {ids}")
        off = tuple(self.dozer_offset) if isinstance(self.dozer_offset, (tuple, list, np.ndarray)) else ()
        if len(off) != 2:
            raise ValueError(f"dozer_offset must be (forward, left) in m, got {self.dozer_offset!r}")
        object.__setattr__(self, "dozer_offset", tuple(_finite("dozer_offset", v) for v in off))
        object.__setattr__(self, "dozer_yaw_deg", _finite("dozer_yaw_deg", self.dozer_yaw_deg))

    @property
    def fixed_ids(self) -> tuple[int, ...]:
        return tuple(m.id for m in self.fixed)

    def fixed_corners(self, marker_id: int) -> np.ndarray:
        """The (4, 3) world corners (m) of fixed marker ``marker_id``, in ``ArucoDetector``'s order."""
        for m in self.fixed:
            if m.id == marker_id:
                return marker_corners((m.x, m.y, m.z), math.radians(m.yaw_deg), self.marker_size)
        raise KeyError(f"{marker_id} is not a fixed marker of this layout (fixed: {list(self.fixed_ids)})")


def marker_corners(centre, yaw: float, size: float) -> np.ndarray:
    """The (4, 3) world corners (m) of a face-up marker of side ``size`` (m) centred at ``centre`` (x, y, z) with
    yaw ``yaw`` (rad), in ``ArucoDetector``'s order (top-left, top-right, bottom-right, bottom-left)."""
    c = np.asarray(centre, dtype=np.float64).reshape(3)
    return c + (_SQUARE * float(size)) @ _rot_z(float(yaw)).T


# ---- camera pose ----------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CameraPose:
    """World to camera: ``p_cam = rotation @ p_world + translation`` (m). ``rms_px`` is the RMS reprojection
    error (pixels) of the fit that gave the pose (NaN when it was not fitted)."""

    rotation: np.ndarray
    translation: np.ndarray
    rms_px: float = float("nan")

    def __post_init__(self) -> None:
        r = np.array(self.rotation, dtype=np.float64)
        t = np.array(self.translation, dtype=np.float64).reshape(-1)
        if r.shape != (3, 3) or not np.all(np.isfinite(r)) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) \
                or np.linalg.det(r) <= 0:
            raise ValueError(f"rotation must be a (3, 3) proper rotation matrix, got {self.rotation!r}")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"translation must be a finite (3,) vector, got {self.translation!r}")
        r.flags.writeable = False
        t.flags.writeable = False
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)
        object.__setattr__(self, "rms_px", float(self.rms_px))

    @classmethod
    def from_rvec(cls, rvec, tvec, rms_px: float = float("nan")) -> CameraPose:
        """From OpenCV's Rodrigues vector and translation (any of the shapes (3,), (3, 1), (1, 3))."""
        rotation, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
        return cls(rotation, np.asarray(tvec, dtype=np.float64).reshape(3), rms_px)

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 1.0, 0.0)) -> CameraPose:
        """A camera at ``eye`` (world, m) looking at ``target``, with the world direction ``up`` towards the
        top of the image (for a camera looking down at the sandbox, ``up = +y`` puts world x along the image's
        columns and y up the image)."""
        eye, target, up = (np.asarray(v, dtype=np.float64).reshape(3) for v in (eye, target, up))
        z = target - eye
        if np.linalg.norm(z) == 0:
            raise ValueError("eye and target must differ")
        z /= np.linalg.norm(z)
        y = -(up - (up @ z) * z)
        if np.linalg.norm(y) < 1e-9:
            raise ValueError("up must not be parallel to the viewing direction")
        y /= np.linalg.norm(y)
        rotation = np.stack([np.cross(y, z), y, z])
        return cls(rotation, -rotation @ eye)

    @property
    def rvec(self) -> np.ndarray:
        """OpenCV's (3, 1) Rodrigues vector of ``rotation``."""
        return cv2.Rodrigues(self.rotation)[0]

    @property
    def position(self) -> np.ndarray:
        """The camera's centre in the world (m)."""
        return -self.rotation.T @ self.translation

    def to_camera(self, points_world) -> np.ndarray:
        """World points (..., 3) into the camera frame."""
        return np.asarray(points_world, dtype=np.float64) @ self.rotation.T + self.translation

    def to_world(self, points_camera) -> np.ndarray:
        """Camera-frame points (..., 3) into the world frame."""
        return (np.asarray(points_camera, dtype=np.float64) - self.translation) @ self.rotation


class DozerPose(NamedTuple):
    """The dozer's reference point ``(x, y)`` (m, world) and ``yaw`` (rad, in [-pi, pi)), as ``SoilSim``'s
    poses. Unpacks as ``(x, y, yaw)``."""

    x: float
    y: float
    yaw: float


# ---- OpenCV compatibility -------------------------------------------------------------------------------
def _dictionary(name: str):
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def marker_image(dictionary: str, marker_id: int, pixels: int, border_bits: int = 1) -> np.ndarray:
    """The (pixels, pixels) uint8 image of marker ``marker_id`` of ``dictionary`` (its black square, without
    a white margin), for printing or for rendering test images. ``generateImageMarker`` (OpenCV 4.7+, 5.x) or
    ``drawMarker`` (older)."""
    d = _dictionary(dictionary)
    if hasattr(cv2.aruco, "generateImageMarker"):
        return cv2.aruco.generateImageMarker(d, int(marker_id), int(pixels), borderBits=int(border_bits))
    return cv2.aruco.drawMarker(d, int(marker_id), int(pixels), borderBits=int(border_bits))  # pragma: no cover


def _detector_parameters():
    params = cv2.aruco.DetectorParameters() if hasattr(cv2.aruco, "DetectorParameters") \
        else cv2.aruco.DetectorParameters_create()  # pragma: no cover - OpenCV < 4.7
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 5
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.01
    return params


def _check_image(image) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 (8-bit grey or BGR), got dtype {image.dtype}")
    if image.ndim == 2 and min(image.shape) >= 8:
        return image
    if image.ndim == 3 and image.shape[2] in (3, 4) and min(image.shape[:2]) >= 8:
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(image, code)
    raise ValueError(f"image must be (rows, cols) grey or (rows, cols, 3|4) BGR(A), at least 8 x 8, "
                     f"got shape {image.shape}")


def _check_intrinsics(intrinsics, distortion) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(intrinsics, Intrinsics):
        raise ValueError(f"intrinsics must be a perception.Intrinsics, got {type(intrinsics).__name__}")
    if distortion is None:
        dist = np.zeros(5)
    else:
        dist = np.asarray(distortion, dtype=np.float64).reshape(-1)
        if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise ValueError(f"distortion must be None (none) or 4, 5, 8, 12 or 14 finite OpenCV coefficients, "
                             f"got {distortion!r}")
    return camera_matrix(intrinsics), dist


def _check_layout(layout) -> MarkerLayout:
    if not isinstance(layout, MarkerLayout):
        raise ValueError(f"layout must be a MarkerLayout, got {type(layout).__name__}")
    return layout


def camera_matrix(intrinsics: Intrinsics) -> np.ndarray:
    """OpenCV's (3, 3) camera matrix of ``intrinsics``."""
    return np.array([[intrinsics.fx, 0.0, intrinsics.cx], [0.0, intrinsics.fy, intrinsics.cy], [0.0, 0.0, 1.0]])


def detect_markers(image, layout: MarkerLayout) -> dict[int, list[np.ndarray]]:
    """Every marker of ``layout``'s dictionary in ``image`` (uint8 grey or BGR): a dict from id to the list of
    its detections, each a (4, 2) float64 array of corner pixels (x = column, y = row) in ``ArucoDetector``'s
    order. An id normally appears once; the list shows duplicates, which the callers refuse."""
    grey = _check_image(image)
    layout = _check_layout(layout)
    d = _dictionary(layout.dictionary)
    if hasattr(cv2.aruco, "ArucoDetector"):
        corners, ids, _ = cv2.aruco.ArucoDetector(d, _detector_parameters()).detectMarkers(grey)
    else:  # pragma: no cover - OpenCV < 4.7
        corners, ids, _ = cv2.aruco.detectMarkers(grey, d, parameters=_detector_parameters())
    found: dict[int, list[np.ndarray]] = {}
    if ids is None:
        return found
    for c, i in zip(corners, np.asarray(ids).reshape(-1)):
        found.setdefault(int(i), []).append(np.asarray(c, dtype=np.float64).reshape(4, 2))
    return found


# ---- calibration ----------------------------------------------------------------------------------------
def calibrate(image, intrinsics: Intrinsics, layout: MarkerLayout, *, distortion=None, min_markers: int | None = None,
              max_rms_px: float = 2.0) -> CameraPose:
    """The camera's pose in the world from the fixed markers in ``image``.

    ``image``: uint8 grey or BGR frame; ``intrinsics``: the camera's (``perception.Intrinsics``, pixels of this
    image); ``layout``: the markers; ``distortion``: OpenCV distortion coefficients or None for none;
    ``min_markers``: how many fixed markers must be seen (default: all of them; one alone gives a pose from
    its 4 corners, poorly conditioned); ``max_rms_px``: the largest RMS reprojection error (pixels) accepted.

    Raises ``MarkerNotFound`` (naming the missing ids) when fewer than ``min_markers`` fixed markers are seen,
    ``CalibrationError`` when a fixed marker is seen twice or the fit's RMS error exceeds ``max_rms_px``.
    """
    layout = _check_layout(layout)
    k, dist = _check_intrinsics(intrinsics, distortion)
    n_fixed = len(layout.fixed)
    need = n_fixed if min_markers is None else min_markers
    if not (isinstance(need, int) and not isinstance(need, bool) and 1 <= need <= n_fixed):
        raise ValueError(f"min_markers must be an integer in [1, {n_fixed}] or None, got {min_markers!r}")
    _finite("max_rms_px", max_rms_px, positive=True)
    found = detect_markers(image, layout)
    seen = tuple(sorted(found))
    doubled = [i for i in layout.fixed_ids if len(found.get(i, ())) > 1]
    if doubled:
        raise CalibrationError(f"fixed markers {doubled} appear more than once in the image: cover the copies")
    present = [i for i in layout.fixed_ids if i in found]
    missing = tuple(i for i in layout.fixed_ids if i not in found)
    if len(present) < need:
        raise MarkerNotFound(f"calibrate: fixed markers {list(missing)} not found in the image (seen: "
                             f"{list(seen) or 'none'}); {need} of the fixed markers {list(layout.fixed_ids)} "
                             f"are needed", missing=missing, seen=seen)
    world = np.concatenate([layout.fixed_corners(i) for i in present])
    pixels = np.concatenate([found[i][0] for i in present])
    centred = world - world.mean(axis=0)
    planar = np.linalg.svd(centred, compute_uv=False)[2] <= 1e-6 * max(1.0, float(np.abs(centred).max()))
    if planar:
        flags = cv2.SOLVEPNP_IPPE
    elif len(world) >= 6:
        flags = cv2.SOLVEPNP_SQPNP
    else:  # pragma: no cover - one non-planar marker cannot happen: a marker is a square
        flags = cv2.SOLVEPNP_ITERATIVE
    ok, rvec, tvec = cv2.solvePnP(world, pixels, k, dist, flags=flags)
    if not ok:
        raise CalibrationError(f"solvePnP found no camera pose from markers {present}")
    rvec, tvec = cv2.solvePnPRefineLM(world, pixels, k, dist, rvec, tvec)
    projected, _ = cv2.projectPoints(world, rvec, tvec, k, dist)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - pixels) ** 2, axis=1))))
    pose = CameraPose.from_rvec(rvec, tvec, rms)
    if rms > max_rms_px or np.any(pose.to_camera(world)[:, 2] <= 0):
        raise CalibrationError(f"calibrate: reprojection error {rms:.2f} px over markers {present} exceeds "
                               f"max_rms_px = {max_rms_px} (or the markers fall behind the camera): check the "
                               f"layout, the intrinsics and that no marker moved")
    return pose


# ---- dozer ----------------------------------------------------------------------------------------------
def _rays_to_plane(pixels: np.ndarray, k: np.ndarray, dist: np.ndarray, pose: CameraPose, z: float) -> np.ndarray:
    """World points (N, 3) where the viewing rays of ``pixels`` (N, 2) meet the plane z = ``z``."""
    norm = cv2.undistortPoints(pixels.reshape(-1, 1, 2), k, dist).reshape(-1, 2)
    rays_cam = np.column_stack([norm, np.ones(len(norm))])
    rays = rays_cam @ pose.rotation  # world directions (R^T d, row-wise)
    eye = pose.position
    if np.any(np.abs(rays[:, 2]) < 1e-9):
        raise CalibrationError("a marker corner's viewing ray is parallel to the marker's plane")
    s = (z - eye[2]) / rays[:, 2]
    if np.any(s <= 0):
        raise CalibrationError(f"the plane z = {z:.3f} m is behind the camera for the dozer's marker")
    return eye + s[:, None] * rays


def locate_dozer(image, intrinsics: Intrinsics, camera_pose: CameraPose, layout: MarkerLayout, *, distortion=None,
                 marker_height: float | None = None) -> DozerPose:
    """The dozer's pose ``(x, y, yaw)`` (m, m, rad, world) from its marker in ``image``.

    ``camera_pose``: from ``calibrate``; ``marker_height``: the world z (m) of the marker's face if known, else
    it is measured (the z of the marker's ``SOLVEPNP_IPPE_SQUARE`` pose). The marker is taken to lie face up
    (the dozer stands on a near-level sandbox): its four corners' rays are intersected with the horizontal
    plane at that height, the centre is their mean and the yaw the mean direction of its edges; then
    ``layout.dozer_offset`` and ``layout.dozer_yaw_deg`` are taken off to give the reference point's pose.

    Raises ``MarkerNotFound`` when the dozer's marker is not in the image, ``CalibrationError`` when it is seen
    more than once.
    """
    layout = _check_layout(layout)
    k, dist = _check_intrinsics(intrinsics, distortion)
    if not isinstance(camera_pose, CameraPose):
        raise ValueError(f"camera_pose must be a CameraPose (from calibrate), got {type(camera_pose).__name__}")
    if marker_height is not None:
        marker_height = _finite("marker_height", marker_height)
    found = detect_markers(image, layout)
    detections = found.get(layout.dozer_id, [])
    if not detections:
        seen = tuple(sorted(found))
        raise MarkerNotFound(f"locate_dozer: the dozer's marker {layout.dozer_id} is not in the image (seen: "
                             f"{list(seen) or 'none'})", missing=(layout.dozer_id,), seen=seen)
    if len(detections) > 1:
        raise CalibrationError(f"the dozer's marker {layout.dozer_id} appears {len(detections)} times in the image")
    pixels = detections[0]
    if marker_height is None:
        ok, _, tvec = cv2.solvePnP(_SQUARE * layout.marker_size, pixels, k, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok:
            raise CalibrationError(f"solvePnP found no pose for the dozer's marker {layout.dozer_id}")
        centre_world = camera_pose.to_world(np.asarray(tvec, dtype=np.float64).reshape(3))
        marker_height = float(centre_world[2])
    w = _rays_to_plane(pixels, k, dist, camera_pose, marker_height)
    centre = w.mean(axis=0)
    ex = (w[1] - w[0]) + (w[2] - w[3])           # the marker's x edges
    ey = (w[0] - w[3]) + (w[1] - w[2])           # its y edges, turned by -90 degrees onto x below
    direction = ex[:2] + np.array([ey[1], -ey[0]])
    marker_yaw = math.atan2(direction[1], direction[0])
    yaw = _wrap(marker_yaw - math.radians(layout.dozer_yaw_deg))
    forward, left = layout.dozer_offset
    c, s = math.cos(yaw), math.sin(yaw)
    x = float(centre[0] - (c * forward - s * left))
    y = float(centre[1] - (s * forward + c * left))
    return DozerPose(x, y, yaw)
