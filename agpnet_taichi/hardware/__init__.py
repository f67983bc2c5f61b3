"""The prototype adapter (paper, section III-C): drive the scaled dozer through one interface, whatever is on
the other end. ``protocol`` is the serial line protocol, ``driver`` the interface and its safety rules,
``SerialDozer`` the prototype over a serial port, ``FakeFirmware`` the firmware's reference behaviour for tests.
``aruco`` (camera calibration and the dozer's pose from ArUco markers) and ``depth`` (depth frames to a height
map) are the perception; ``SimDozer`` mirrors legs into ``SoilSim``, ``controller`` closes them on the measured pose,
``replay`` plays a recorded log, ``session`` records a run and ``compare`` replays it in the simulator (``agpnet
compare``); ``mesh`` turns height maps into solids and back. See ``docs/hardware.md``."""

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

# the simulator mirror, closed-loop legs, replay, sessions
from .controller import Gains, LegController, LegReport, LegTimeout, Timeouts, Tolerances
from .mirror import EpisodeSummary, run_episode
from .replay import ReplayDozer
from .session import Session, SessionRecorder, load_session
from .sim_dozer import SimDozer, action_legs, apply_dumps, site_sandbox, step_dumps

__all__ += ["EpisodeSummary", "Gains", "LegController", "LegReport", "LegTimeout", "ReplayDozer", "Session", "SessionRecorder",
            "SimDozer", "Timeouts", "Tolerances", "action_legs", "apply_dumps", "load_session", "run_episode",
            "site_sandbox", "step_dumps"]
