"""The driver interface every dozer backend implements, and the safety rules they all share.

A driver commands three motors (left track, right track, blade) with velocities in fractions of each motor's
full speed, -1 .. 1. The rules live here, once, so that the simulator, the serial link and a replay behave alike:

- every command is clamped to ``Limits`` (velocity, and acceleration relative to the last command), quantised to
  the wire's per-mille resolution, and the ``Applied`` result says what was sent and which motors were clamped;
- ``estop()`` latches: every command after it raises ``EStopLatched`` until ``reset_estop()``;
- ``close()`` (and leaving a ``with`` block, even on an exception) stops the motors first;
- a failed command makes a best-effort stop before its error propagates;
- ``check_target(x, y)`` refuses any target outside the ``Sandbox`` (every target, when there is none).

Backends implement the ``_send_*`` hooks; they never see a command that broke a rule.
"""

from __future__ import annotations

import abc
import math
import numbers
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from .protocol import VELOCITY_SCALE

MOTORS = ("left", "right", "blade")
_EPS = 1e-9
"""Slack when turning limits into whole wire units, so that 0.3 full speed is 300 units, not 299."""


class HardwareError(RuntimeError):
    """Base of the errors a driver raises about the machine or its link (bad arguments raise ValueError)."""


class EStopLatched(HardwareError):
    """A command after an emergency stop; the motors stay stopped until ``reset_estop()``."""


class OutsideSandbox(HardwareError):
    """A target outside the sandbox; nothing was sent."""


class LinkLost(HardwareError):
    """The link to the machine failed (no acknowledgement, no heartbeat, port error); a best-effort stop was sent
    and the firmware's watchdog stops the motors in any case. Close the driver and open a new one."""


def checked_real(value, name: str, lo: float, hi: float, inf_ok: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number in [{lo}, {hi}], got {value!r}")
    value = float(value)
    if not (math.isfinite(value) or (inf_ok and value == math.inf)) or not lo <= value <= hi:
        raise ValueError(f"{name} must be a {'' if inf_ok else 'finite '}number in [{lo}, {hi}], got {value!r}")
    return value


def _triple(value, name: str, lo: float, hi: float, inf_ok: bool = False) -> tuple[float, float, float]:
    if isinstance(value, numbers.Real):
        value = (value,) * 3
    if not (isinstance(value, (tuple, list)) and len(value) == 3):
        raise ValueError(f"{name} must be one number or three ({', '.join(MOTORS)}), got {value!r}")
    return tuple(checked_real(v, f"{name}[{m}]", lo, hi, inf_ok) for v, m in zip(value, MOTORS))


@dataclass(frozen=True)
class Limits:
    """What every command is clamped to, per motor (left, right, blade); one number sets all three."""

    max_velocity: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Largest |velocity|, a fraction of full speed in (0, 1]."""
    max_acceleration: tuple[float, float, float] = (2.0, 2.0, 4.0)
    """Largest change of velocity per second (full speeds per second, > 0; inf: no limit)."""
    max_interval: float = 0.1
    """Longest time (s) one command's change is credited with: after a pause (or from rest, after a stop) the
    velocity still changes by at most ``max_acceleration * max_interval`` per command, since the motor did not
    ramp during the pause."""

    def __post_init__(self):
        object.__setattr__(self, "max_velocity", _triple(self.max_velocity, "max_velocity", _EPS, 1.0))
        object.__setattr__(self, "max_acceleration",
                           _triple(self.max_acceleration, "max_acceleration", _EPS, math.inf, inf_ok=True))
        object.__setattr__(self, "max_interval", checked_real(self.max_interval, "max_interval", 1e-3, 10.0))


@dataclass(frozen=True)
class Sandbox:
    """The rectangle (m, world frame) that every target must lie in: x0 <= x <= x1, y0 <= y <= y1."""

    x0: float
    y0: float
    x1: float
    y1: float

    def __post_init__(self):
        for name in ("x0", "y0", "x1", "y1"):
            object.__setattr__(self, name, checked_real(getattr(self, name), name, -1e6, 1e6))
        if not (self.x0 < self.x1 and self.y0 < self.y1):
            raise ValueError(f"a Sandbox needs x0 < x1 and y0 < y1, got x {self.x0}..{self.x1}, "
                             f"y {self.y0}..{self.y1}")

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1

    def check(self, x, y) -> None:
        """Raise ``OutsideSandbox`` unless (x, y) lies in the rectangle."""
        x, y = checked_real(x, "x", -math.inf, math.inf), checked_real(y, "y", -math.inf, math.inf)
        if not self.contains(x, y):
            raise OutsideSandbox(f"target ({x:.3f}, {y:.3f}) m is outside the sandbox x in [{self.x0}, {self.x1}], "
                                 f"y in [{self.y0}, {self.y1}]")


@dataclass(frozen=True)
class Applied:
    """The velocities a command actually set (fractions of full speed) and why they differ from the request."""

    left: float
    right: float
    blade: float
    requested: tuple[float, float, float]
    clamped: tuple[str, ...]
    """The motors whose velocity a limit changed (empty: none; per-mille rounding does not count)."""

    @property
    def values(self) -> tuple[float, float, float]:
        return self.left, self.right, self.blade


class DozerDriver(abc.ABC):
    """Commands the three motors under the safety rules above. A context manager: leaving it stops the motors.

    ``watchdog_timeout`` (s) is the firmware's: after that long without a command the motors are stopped, so
    the acceleration limit then counts from zero again. ``clock`` (monotonic seconds) is for tests."""

    def __init__(self, limits: Limits | None = None, sandbox: Sandbox | None = None,
                 watchdog_timeout: float = 0.5, clock: Callable[[], float] = time.monotonic):
        limits = Limits() if limits is None else limits
        if not isinstance(limits, Limits):
            raise ValueError(f"limits must be a Limits, got {type(limits).__name__}")
        if not (sandbox is None or isinstance(sandbox, Sandbox)):
            raise ValueError(f"sandbox must be a Sandbox or None, got {type(sandbox).__name__}")
        self.limits = limits
        self.sandbox = sandbox
        self.watchdog_timeout = checked_real(watchdog_timeout, "watchdog_timeout", 1e-3, 60.0)
        self._clock = clock
        self._lock = threading.RLock()
        self._estopped = False
        self._closed = False
        self._last_units = (0, 0, 0)
        self._last_time: float | None = None

    # ---- the interface ---------------------------------------------------------------------------------
    def command(self, left, right, blade) -> Applied:
        """Set the three velocities (fractions of full speed, each in [-1, 1]) within the limits."""
        requested = tuple(checked_real(v, m, -1.0, 1.0) for v, m in zip((left, right, blade), MOTORS))
        with self._lock:
            self._check_open()
            if self._estopped:
                raise EStopLatched("emergency stop is latched: the command is refused and the motors stay "
                                   "stopped; call reset_estop() first")
            now = self._clock()
            units, clamped = self._limit(requested, now)
            try:
                applied = tuple(self._send_velocity(units))
            except EStopLatched:
                self._estopped = True
                self._last_units = (0, 0, 0)
                raise
            except BaseException:
                self._last_units = (0, 0, 0)
                self._stop_best_effort()
                raise
            clamped |= {m for m, a, u in zip(MOTORS, applied, units) if a != u}
            self._last_units, self._last_time = applied, now
            return Applied(*(a / VELOCITY_SCALE for a in applied), requested=requested,
                           clamped=tuple(m for m in MOTORS if m in clamped))

    def stop(self) -> None:
        """All motors to zero now (no acceleration limit on stopping); not latched."""
        with self._lock:
            self._check_open()
            self._last_units, self._last_time = (0, 0, 0), None
            self._send_stop()

    def estop(self) -> None:
        """Emergency stop: latched here first, then sent; refuses every command until ``reset_estop()``."""
        with self._lock:
            self._estopped = True
            self._last_units = (0, 0, 0)
            if not self._closed:
                self._send_estop()

    def reset_estop(self) -> None:
        """Clear the e-stop latch (on the machine, then here); the motors stay at zero."""
        with self._lock:
            self._check_open()
            self._send_reset()
            self._estopped = False
            self._last_units, self._last_time = (0, 0, 0), None

    def check_target(self, x, y) -> None:
        """Raise ``OutsideSandbox`` unless (x, y) (m) lies in the sandbox; with no sandbox every target is
        refused. The closed-loop legs call this before they move."""
        if self.sandbox is None:
            raise OutsideSandbox(f"no sandbox configured: target ({x!r}, {y!r}) refused")
        self.sandbox.check(x, y)

    def poll(self) -> None:
        """Process what the machine sent (heartbeats) and raise if the link failed; a no-op where there is no
        link. A controller that pauses between commands calls this to notice a lost link early."""

    def close(self) -> None:
        """Stop the motors, then release the link. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._stop_for_close()
            except BaseException:
                self._stop_best_effort()
                raise
            finally:
                self._close_link()

    @property
    def estopped(self) -> bool:
        return self._estopped

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
            return
        try:
            self.close()
        except Exception as e:  # keep the original error; say that closing failed too
            if hasattr(exc, "add_note"):
                exc.add_note(f"closing the driver failed as well: {type(e).__name__}: {e}")

    # ---- the rules -------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise HardwareError("the driver is closed")

    def _limit(self, requested, now: float) -> tuple[tuple[int, int, int], set[str]]:
        """Clamp to the velocity limit and to the acceleration limit around the last command, in wire units."""
        dt = math.inf if self._last_time is None else max(0.0, now - self._last_time)
        base = self._last_units if dt < self.watchdog_timeout else (0, 0, 0)
        credit = min(dt, self.limits.max_interval)
        units, clamped = [], set()
        for m, v, b, vmax, amax in zip(MOTORS, requested, base, self.limits.max_velocity,
                                       self.limits.max_acceleration):
            want = round(v * VELOCITY_SCALE)
            top = math.floor(vmax * VELOCITY_SCALE + _EPS)
            step = 2 * VELOCITY_SCALE if amax == math.inf else math.floor(amax * credit * VELOCITY_SCALE + _EPS)
            u = min(max(want, -top, b - step), top, b + step)
            if u != want:
                clamped.add(m)
            units.append(u)
        return tuple(units), clamped

    # ---- what a backend implements ---------------------------------------------------------------------
    @abc.abstractmethod
    def _send_velocity(self, units: tuple[int, int, int]) -> tuple[int, int, int]:
        """Apply velocities in wire units (per-mille); return those the machine reports applied."""

    @abc.abstractmethod
    def _send_stop(self) -> None:
        """All motors to zero, confirmed."""

    @abc.abstractmethod
    def _send_estop(self) -> None:
        """Emergency stop, latched on the machine."""

    @abc.abstractmethod
    def _send_reset(self) -> None:
        """Clear the machine's e-stop latch."""

    def _stop_for_close(self) -> None:
        self._send_stop()

    def _stop_best_effort(self) -> None:
        """After a failure: try to stop, never raise (the original error matters more)."""
        try:
            self._send_stop()
        except Exception:
            pass

    def _close_link(self) -> None:
        """Release the port or whatever the backend holds."""
