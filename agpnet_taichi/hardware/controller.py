"""The closed-loop leg controller: run an environment leg (start pose -> end pose, blade down or up) on a real
machine, closed on the measured pose, not on timing.

``LegController(driver, pose_source).run_leg(start, end, blade_down)``:

1. check the leg's end with ``driver.check_target`` (``OutsideSandbox`` before any motion);
2. rotate in place to the heading of travel (towards the end, or away from it when the leg reverses, as
   ``substeps.plan_leg`` decides: forward when the displacement is not behind the start heading) until
   |yaw error| < ``tolerances.yaw``;
3. drive towards the end, with a proportional heading correction towards the end point, until the along-track
   distance left is < ``tolerances.distance`` (an overshoot ends the phase too);
4. rotate in place to the end pose's yaw (the turn legs of a plan are this phase alone);
5. ``driver.stop()``.

The blade motor is held at ``gains.blade_down`` or ``gains.blade_up`` (its position command, sent on the blade
channel of every command) during the leg. Each phase has a timeout (``timeouts``, seconds on ``clock``): when it
runs out the motors are stopped and ``LegTimeout`` (a ``HardwareError``) is raised. Any error stops the motors
(``finally``) before it propagates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..checks import positive
from .driver import HardwareError


class LegTimeout(HardwareError):
    """A phase of a leg did not reach its tolerance in time (blocked, slipping, or lost); the motors were
    stopped."""


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class Tolerances:
    yaw: float = math.radians(2.0)
    """|yaw error| (rad) that ends a rotation."""
    distance: float = 0.01
    """Along-track distance (m) left that ends a drive; also the shortest leg that drives at all."""

    def __post_init__(self):
        positive("tolerances.yaw", self.yaw)
        positive("tolerances.distance", self.distance)


@dataclass(frozen=True)
class Timeouts:
    rotate: float = 20.0
    """Longest rotation (s)."""
    drive: float = 60.0
    """Longest drive (s)."""

    def __post_init__(self):
        positive("timeouts.rotate", self.rotate)
        positive("timeouts.drive", self.drive)


@dataclass(frozen=True)
class Gains:
    """Track commands are fractions of full speed: turn = clip(yaw_p * yaw error, +-max_turn) on each track
    (left -, right +), at least min_turn while turning; drive = clip(distance_p * distance left, min_speed,
    max_speed), plus the heading correction heading_p * heading error (clipped to +-max_turn)."""

    yaw_p: float = 1.0
    max_turn: float = 0.4
    min_turn: float = 0.05
    distance_p: float = 2.0
    max_speed: float = 0.6
    min_speed: float = 0.08
    heading_p: float = 1.5
    blade_down: float = -1.0
    """The blade channel's value while the blade is down."""
    blade_up: float = 1.0
    """The blade channel's value while the blade is up."""

    def __post_init__(self):
        for name in ("yaw_p", "max_turn", "min_turn", "distance_p", "max_speed", "min_speed", "heading_p"):
            positive(f"gains.{name}", getattr(self, name))
        for name in ("max_turn", "min_turn", "max_speed", "min_speed"):
            if getattr(self, name) > 1:
                raise ValueError(f"gains.{name} must be at most 1 (full speed), got {getattr(self, name)!r}")
        if self.min_turn > self.max_turn or self.min_speed > self.max_speed:
            raise ValueError("gains.min_turn and gains.min_speed must not exceed max_turn and max_speed")
        for name in ("blade_down", "blade_up"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not -1 <= v <= 1:
                raise ValueError(f"gains.{name} must be a number in [-1, 1], got {v!r}")


@dataclass(frozen=True)
class LegReport:
    """How a leg went: the measured pose at its end, its errors there and the commands it took."""

    pose: np.ndarray
    position_error: float
    """Distance (m) from the measured end position to the leg's end."""
    yaw_error: float
    """Signed yaw error (rad) at the end: the leg's end yaw less the measured one."""
    commands: int
    duration: float


def _pose(value, name: str) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be a finite pose (x, y, yaw) of shape (3,), got {value!r}")
    return p


class LegController:
    """Runs legs on ``driver`` (a ``DozerDriver``), closed on ``pose_source()`` (the measured (x, y, yaw)).

    ``clock`` (s) times the phases' timeouts, and ``sleep(period)`` paces the loop between commands; for a
    simulated machine pass its clock and a no-op sleep (``period`` 0) so that each poll sees one time step."""

    def __init__(self, driver, pose_source: Callable[[], np.ndarray], tolerances: Tolerances | None = None,
                 timeouts: Timeouts | None = None, gains: Gains | None = None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 period: float = 0.05):
        self.driver, self.pose_source = driver, pose_source
        self.tolerances = Tolerances() if tolerances is None else tolerances
        self.timeouts = Timeouts() if timeouts is None else timeouts
        self.gains = Gains() if gains is None else gains
        self.clock, self.sleep = clock, sleep
        if isinstance(period, bool) or not isinstance(period, (int, float)) or not 0 <= period <= 1:
            raise ValueError(f"period must be a number in [0, 1] (s), got {period!r}")
        self.period = float(period)
        self._commands = 0

    def run_legs(self, legs) -> list[LegReport]:
        """Run (name, start, end, blade_down) legs in order (``sim_dozer.action_legs``' six, for an action)."""
        return [self.run_leg(start, end, blade_down) for _, start, end, blade_down in legs]

    def run_leg(self, start, end, blade_down: bool) -> LegReport:
        start, end = _pose(start, "start"), _pose(end, "end")
        self.driver.check_target(float(end[0]), float(end[1]))  # refused before anything moves
        blade = self.gains.blade_down if blade_down else self.gains.blade_up
        t0, self._commands = self.clock(), 0
        try:
            disp = end[:2] - start[:2]
            distance = float(np.hypot(*disp))
            if distance >= self.tolerances.distance:
                forward = disp[0] * math.cos(start[2]) + disp[1] * math.sin(start[2]) >= 0
                travel = math.atan2(disp[1], disp[0]) + (0.0 if forward else math.pi)
                self._rotate(travel, blade, "rotate to the heading of travel")
                self._drive(end, forward, blade)
            self._rotate(float(end[2]), blade, "rotate to the end heading")
            self.driver.stop()
        finally:
            try:
                self.driver.stop()
            except Exception:  # the original error matters more; the firmware's watchdog stops in any case
                pass
        pose = _pose(self.pose_source(), "pose_source()")
        return LegReport(pose, float(np.hypot(*(end[:2] - pose[:2]))), _wrap(float(end[2] - pose[2])),
                         self._commands, self.clock() - t0)

    # ---- phases -----------------------------------------------------------------------------------------
    def _send(self, left: float, right: float, blade: float) -> None:
        self.driver.command(float(np.clip(left, -1, 1)), float(np.clip(right, -1, 1)), blade)
        self._commands += 1
        self.driver.poll()
        if self.period:
            self.sleep(self.period)

    def _timeout(self, what: str, limit: float, detail: str) -> LegTimeout:
        self.driver.stop()
        return LegTimeout(f"leg phase '{what}' did not finish within {limit:g} s ({detail}); motors stopped")

    def _rotate(self, yaw: float, blade: float, what: str) -> None:
        g, limit = self.gains, self.timeouts.rotate
        t0 = self.clock()
        while True:
            err = _wrap(yaw - float(_pose(self.pose_source(), "pose_source()")[2]))
            if abs(err) < self.tolerances.yaw:
                return
            if self.clock() - t0 > limit:
                raise self._timeout(what, limit, f"yaw error {math.degrees(err):.1f} deg")
            w = math.copysign(min(max(g.yaw_p * abs(err), g.min_turn), g.max_turn), err)
            self._send(-w, w, blade)

    def _drive(self, end: np.ndarray, forward: bool, blade: float) -> None:
        g, tol, limit = self.gains, self.tolerances, self.timeouts.drive
        sign = 1.0 if forward else -1.0
        t0 = self.clock()
        while True:
            x, y, yaw = _pose(self.pose_source(), "pose_source()")
            dx, dy = end[0] - x, end[1] - y
            f = np.array([math.cos(yaw), math.sin(yaw)]) * sign  # the direction of travel
            along = float(dx * f[0] + dy * f[1])
            if along < tol.distance:
                return
            if self.clock() - t0 > limit:
                raise self._timeout("drive to the end", limit, f"{along:.3f} m left")
            v = sign * min(max(g.distance_p * along, g.min_speed), g.max_speed)
            # Steer the direction of travel at the end point; hold the heading in the last few centimetres.
            if math.hypot(dx, dy) > 2 * tol.distance:
                err = _wrap(math.atan2(dy, dx) - math.atan2(f[1], f[0]))
            else:
                err = 0.0
            w = float(np.clip(g.heading_p * err, -g.max_turn, g.max_turn))
            self._send(v - w, v + w, blade)
