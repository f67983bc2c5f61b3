"""The prototype adapter (paper, section III-C): drive the scaled dozer through one interface, whatever is on
the other end. ``protocol`` is the serial line protocol, ``driver`` the interface and its safety rules,
``SerialDozer`` the prototype over a serial port, ``FakeFirmware`` the firmware's reference behaviour for tests.
``aruco`` (camera calibration and the dozer's pose from ArUco markers) and ``depth`` (depth frames to a height
map) are the perception. See ``docs/hardware.md``."""

from .driver import (MOTORS, Applied, DozerDriver, EStopLatched, HardwareError, Limits, LinkLost, OutsideSandbox,
                     Sandbox)
from .fake_firmware import FakeFirmware, pty_link
from .protocol import PROTOCOL_VERSION, ProtocolError, decode, encode
from .serial_dozer import SerialDozer

__all__ = ["MOTORS", "PROTOCOL_VERSION", "Applied", "DozerDriver", "EStopLatched", "FakeFirmware",
           "HardwareError", "Limits", "LinkLost", "OutsideSandbox", "ProtocolError", "Sandbox", "SerialDozer",
           "decode", "encode", "pty_link"]

# perception
from .aruco import (CalibrationError, CameraPose, DozerPose, FixedMarker, MarkerLayout, MarkerNotFound,
                    calibrate, locate_dozer)
from .depth import DepthFrameError, ProjectedHeights, project_depth

__all__ += ["CalibrationError", "CameraPose", "DepthFrameError", "DozerPose", "FixedMarker", "MarkerLayout",
            "MarkerNotFound", "ProjectedHeights", "calibrate", "locate_dozer", "project_depth"]
