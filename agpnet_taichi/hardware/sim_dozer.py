"""``SimDozer``: the simulator behind the driver interface, so that an environment's actions can be mirrored
leg by leg through the same calls that drive the prototype.

Two ways to move it:

- ``run_leg(start, end, blade_down)``: one leg exactly as the environment drives it (``SoilSim.drive`` with the
  same arguments), after the driver's checks (closed, e-stop latched, ``check_target`` on the leg's end). This
  is the unit at which an environment action is mirrored: ``action_legs(env, action)`` gives its six legs.
- ``command(left, right, blade)``: velocity commands under the driver's limits. Each command integrates a
  differential-drive pose over one fixed time step ``dt`` on the dozer's own simulated clock (``time``), so a
  closed-loop controller can be tested deterministically and fast. Velocity commands move the pose only, never
  soil: only ``run_leg`` grades.

``pose()`` is the measurement: (x, y, yaw), m and rad.
"""

from __future__ import annotations

import math

import numpy as np

from ..env.six_legs import plan_action
from ..sim import SoilSim
from ..sim.observation import pixel_centres
from .driver import DozerDriver, EStopLatched, Limits, Sandbox
from .protocol import VELOCITY_SCALE


def site_sandbox(sim) -> Sandbox:
    """The whole site of a ``SoilSim`` (or a ``SimConfig``) as a sandbox."""
    config = getattr(sim, "config", sim)
    width, height = config.extent
    return Sandbox(0.0, 0.0, float(width), float(height))


def action_legs(env, action, index: int = 0) -> list[tuple[str, np.ndarray, np.ndarray, bool]]:
    """The six legs (name, start (3,), end (3,), blade_down) that ``GradingCore.step`` drives for ``action``
    (p, s) in env ``index`` from its current state; ``env`` is a ``GradingEnv``, a ``GradingVectorEnv`` or their
    ``GradingCore``. Call it before the step.

    Computed exactly as the step does: p and s are the action's pixel centres at the believed pose, the legs
    start from the true pose, and a failed action (p or s outside the site) is run as the step runs it: p and
    s at the machine, so that only the last leg (turn to the piles) may move it."""
    core = env_core(env)
    if not (isinstance(index, (int, np.integer)) and 0 <= index < core.num_envs):
        raise ValueError(f"index must be an env index in [0, {core.num_envs - 1}], got {index!r}")
    a = np.asarray(action)
    n = core.action_space.nvec[0]
    if a.shape != (2,) or not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() >= n:
        raise ValueError(f"action must be two integer pixel indices in [0, {n}), got {action!r}")
    i = slice(index, index + 1)
    c = core.config
    pose = core.pose[i]
    points = pixel_centres(core.believed_pose()[i], a[None].astype(np.int64), c.observation, c.sim.cell_size)
    width, height = c.sim.extent
    failed = ((points[..., 0] < 0) | (points[..., 0] > width) | (points[..., 1] < 0)
              | (points[..., 1] > height)).any(axis=1)
    p = np.where(failed[:, None], pose[:, :2], points[:, 0])
    s = np.where(failed[:, None], pose[:, :2], points[:, 1])
    face = np.array([core.scenarios[index].pose[2]])
    return [(leg.name, leg.start[0].copy(), leg.end[0].copy(), leg.blade_down)
            for leg in plan_action(pose, p, s, face)]


def env_core(env):
    if hasattr(env, "pose") and hasattr(env, "scenarios"):
        return env
    core = getattr(env, "core", None)
    return env.unwrapped.core if core is None else core  # a Gymnasium wrapper (PoseNoise): the env it wraps


def step_dumps(env, index: int = 0) -> list[dict]:
    """The dumper's loads that the env's next step drops in env ``index`` after its legs, as keyword arguments
    of ``SoilSim.drop`` (x, y, volume, height, radius, seed), with the seeds the step will draw from the env's
    generator (drawn here from a copy of it, so the env is left as it is). Call it before ``env.step``; it
    assumes, as ``GradingCore.step`` does, that nothing else draws from the env's generator during a step."""
    core = env_core(env)
    rng = core.rngs[index]
    due = core.scenarios[index].dumps_after(int(core.actions[index]) + 1)
    if not due:
        return []
    copy = np.random.Generator(type(rng.bit_generator)())
    copy.bit_generator.state = rng.bit_generator.state
    return [{"x": d.x, "y": d.y, "volume": d.volume, "height": d.height, "radius": d.radius,
             "seed": int(copy.integers(2**31))} for d in due]


def apply_dumps(sim, dumps: list[dict], env_index: int = 0) -> None:
    """Drop ``step_dumps``' loads into ``sim``'s env ``env_index`` as the env's step does: in one batch."""
    if dumps:
        sim.drop([d["x"] for d in dumps], [d["y"] for d in dumps], [d["volume"] for d in dumps],
                 height=[d["height"] for d in dumps], radius=[d["radius"] for d in dumps],
                 envs=[env_index] * len(dumps), seed=[d["seed"] for d in dumps])


def _pose(value, name: str) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be a finite pose (x, y, yaw) of shape (3,), got {value!r}")
    return p.copy()


class SimDozer(DozerDriver):
    """A ``DozerDriver`` on environment ``env_index`` of a ``SoilSim``.

    ``pose`` is the initial pose (default the centre of the site, yaw 0). Velocity commands: a full-speed track
    moves at ``top_speed`` m/s (default the machine's forward speed), the tracks are ``track_width`` m apart
    (default the blade's width), and each command holds for ``dt`` s of simulated time. ``sandbox`` defaults to
    the whole site. ``log`` records every leg and command, in order (``ReplayDozer`` plays it back)."""

    def __init__(self, sim, env_index: int = 0, limits: Limits | None = None, sandbox: Sandbox | None = None,
                 pose=None, dt: float = 0.05, top_speed: float | None = None, track_width: float | None = None,
                 watchdog_timeout: float = 0.5):
        if not isinstance(sim, SoilSim):
            raise ValueError(f"sim must be a SoilSim, got {type(sim).__name__}")
        if not (isinstance(env_index, (int, np.integer)) and 0 <= env_index < sim.num_envs):
            raise ValueError(f"env_index must be an integer in [0, {sim.num_envs - 1}], got {env_index!r}")
        for name, value in (("dt", dt), ("top_speed", top_speed), ("track_width", track_width)):
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        self.time = 0.0
        """Simulated seconds: ``dt`` per velocity command, the leg's duration per ``run_leg``."""
        super().__init__(limits, site_sandbox(sim) if sandbox is None else sandbox, watchdog_timeout,
                         clock=lambda: self.time)
        m = sim.config.machine
        self.sim, self.env_index, self.dt = sim, int(env_index), float(dt)
        self.top_speed = float(m.forward_speed if top_speed is None else top_speed)
        self.track_width = float(m.blade.width if track_width is None else track_width)
        width, height = sim.config.extent
        self._pose = np.array([width / 2, height / 2, 0.0]) if pose is None else _pose(pose, "pose")
        self.velocities = (0.0, 0.0, 0.0)
        """The applied (left, right, blade) velocities, fractions of full speed."""
        self.blade = 0.0
        """The blade motor's integral of its velocity (full-speed seconds): a stand-in for its position."""
        self.log: list[tuple] = []
        """("leg", start, end, blade_down) and ("command", left, right, blade) entries, in order."""

    # ---- the measurement -------------------------------------------------------------------------------
    def pose(self) -> np.ndarray:
        """The current pose (x, y, yaw): the measurement a controller closes on."""
        return self._pose.copy()

    def set_pose(self, pose) -> None:
        """Place the machine (no motion, no soil change), e.g. at an episode's start."""
        self._pose = _pose(pose, "pose")

    # ---- legs -------------------------------------------------------------------------------------------
    def run_leg(self, start, end, blade_down: bool = True):
        """Drive one leg exactly as the environment does (``SoilSim.drive(start, end, blade_down)``) in env
        ``env_index``; the other envs of the simulator get a zero-length leg, which changes nothing. Refused
        (``EStopLatched``, ``OutsideSandbox``, ``HardwareError`` when closed) before anything moves. Returns the
        ``LegResult``; the pose becomes ``end`` and ``time`` advances by the leg's duration."""
        start, end = _pose(start, "start"), _pose(end, "end")
        with self._lock:
            self._check_open()
            if self._estopped:
                raise EStopLatched("emergency stop is latched: the leg is refused; call reset_estop() first")
            self.check_target(end[0], end[1])
            b = self.sim.num_envs
            if b == 1:
                starts, ends = start, end
            else:  # every other env idles in place at the site's centre (its leg has no length: no soil moves)
                width, height = self.sim.config.extent
                starts = np.tile([width / 2, height / 2, 0.0], (b, 1))
                ends = starts.copy()
                starts[self.env_index], ends[self.env_index] = start, end
            result = self.sim.drive(starts, ends, blade_down=bool(blade_down))
            self._pose = end
            self.time += float(result.duration[self.env_index])
            self.log.append(("leg", start, end.copy(), bool(blade_down)))
            return result

    # ---- the backend hooks ------------------------------------------------------------------------------
    def _send_velocity(self, units):
        left, right, blade = (u / VELOCITY_SCALE for u in units)
        v = 0.5 * (left + right) * self.top_speed
        w = (right - left) * self.top_speed / self.track_width
        x, y, yaw = self._pose
        # Exact arc of a constant (v, w) over dt (a straight line when w is 0).
        if abs(w) < 1e-12:
            x, y = x + v * self.dt * math.cos(yaw), y + v * self.dt * math.sin(yaw)
        else:
            x += v / w * (math.sin(yaw + w * self.dt) - math.sin(yaw))
            y -= v / w * (math.cos(yaw + w * self.dt) - math.cos(yaw))
        yaw = math.atan2(math.sin(yaw + w * self.dt), math.cos(yaw + w * self.dt))
        self._move_to(x, y, yaw)
        self.blade += blade * self.dt
        self.velocities = (left, right, blade)
        self.time += self.dt
        self.log.append(("command", left, right, blade))
        return tuple(units)

    def _move_to(self, x: float, y: float, yaw: float) -> None:
        """Where a velocity command's motion lands; a test double overrides it (a blocked machine)."""
        self._pose = np.array([x, y, yaw])

    def _send_stop(self) -> None:
        self.velocities = (0.0, 0.0, 0.0)

    def _send_estop(self) -> None:
        self.velocities = (0.0, 0.0, 0.0)

    def _send_reset(self) -> None:
        self.velocities = (0.0, 0.0, 0.0)
