"""Run one environment episode on a driver: every action's six legs (``sim_dozer.action_legs``) go to the
machine while the environment steps too, and, with a ``SessionRecorder``, everything sent and measured is
recorded.

- A ``SimDozer`` without a controller mirrors the episode exactly: its legs through ``SimDozer.run_leg``, the
  dumper's loads through ``step_dumps``/``apply_dumps``; its soil starts from the env's state after the reset.
- With a ``LegController`` (the prototype, or a ``SimDozer``'s velocity commands), each leg is closed on the
  controller's ``pose_source``; the recorder then gets every motor command as the driver applied it.

See ``docs/hardware.md`` ("Running an episode on a driver").
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .sim_dozer import SimDozer, env_core, action_legs, apply_dumps, step_dumps


@dataclass(frozen=True)
class EpisodeSummary:
    steps: int
    """Actions run."""
    pose: np.ndarray
    """The last measured pose (x, y, yaw)."""
    terminated: bool
    truncated: bool
    reward: float
    """The env's total reward."""
    session: Path | None
    """The saved session file (None without a recorder)."""
    reports: tuple = ()
    """The controller's ``LegReport`` of every leg, in order (empty without a controller)."""

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


class _Stamps:
    """Strictly increasing timestamps from ``clock`` (a monotonic clock may repeat a value between calls)."""

    def __init__(self, clock: Callable[[], float]):
        self.clock, self.last = clock, -math.inf

    def __call__(self) -> float:
        t = float(self.clock())
        self.last = t if t > self.last else math.nextafter(self.last, math.inf)
        return self.last


class _RecordingDriver:
    """The driver as the controller sees it, with each applied command passed to ``record``."""

    def __init__(self, driver, record: Callable[..., None]):
        self._driver, self._record = driver, record

    def command(self, left, right, blade):
        applied = self._driver.command(left, right, blade)
        self._record(*applied.values)
        return applied

    def __getattr__(self, name):
        return getattr(self._driver, name)


def run_episode(env, policy, driver, *, controller=None, recorder=None, measure=None, seed=None,
                clock: Callable[[], float] = time.monotonic) -> EpisodeSummary:
    """Reset ``env`` (a single ``GradingEnv``, possibly wrapped) with ``seed`` and run ``policy`` (its
    ``act(obs[None])[0]``) until the episode ends, each action's legs sent to ``driver``: through
    ``driver.run_leg`` for a ``SimDozer`` without a ``controller``, else through ``controller.run_leg``
    (``controller.driver`` must be ``driver``). ``measure()`` gives the measured height map (m, the sim's grid):
    by default a ``SimDozer``'s soil; on hardware, e.g. ``lambda: project_depth(grab(), ...).heights``.

    ``recorder``: the pose and map before the first step, then per step its action, legs, the controller's
    commands, and the pose and map after it, stamped by ``clock`` (seconds, monotonic); saved after the
    initial state and after every step, so an error leaves the session up to the last whole step. The driver
    is stopped in a ``finally`` (not closed: the caller owns it)."""
    mirror = isinstance(driver, SimDozer) and controller is None
    if controller is None and not mirror:
        raise ValueError(f"a {type(driver).__name__} driver needs a controller (a LegController) to run legs; "
                         "only a SimDozer runs them itself")
    if controller is not None and controller.driver is not driver:
        raise ValueError("controller.driver must be the driver the episode runs on")
    pose_source = driver.pose if controller is None else controller.pose_source
    if measure is None and isinstance(driver, SimDozer):
        def measure():
            return driver.sim.heights()[driver.env_index]
    if recorder is not None and measure is None:
        raise ValueError("a recorder needs measure(): the measured height map after each step")
    stamp = _Stamps(clock)
    obs, _ = env.reset(seed=seed)
    if isinstance(driver, SimDozer):  # the simulated machine starts where the env does
        core = env_core(env)
        driver.set_pose(core.pose[0])
        if mirror:
            driver.sim.set_state(core.sim.get_state())
    steps, reward, terminated, truncated, ok = 0, 0.0, False, False, False
    reports: list = []
    saved = None

    def observe():
        pose = np.asarray(pose_source(), np.float64)
        if recorder is not None:
            recorder.pose(stamp(), pose)
            recorder.height_map(stamp(), measure())
        return pose

    if controller is not None and recorder is not None:
        sent = _RecordingDriver(driver, lambda *v: recorder.command(stamp(), *v))
        controller.driver = sent
    try:
        pose = observe()
        saved = recorder.save() if recorder is not None else None
        while not (terminated or truncated):
            action = np.asarray(policy.act(obs[None]))[0]
            legs = action_legs(env, action)
            dumps = step_dumps(env) if mirror else []
            if recorder is not None:
                recorder.begin_step(stamp(), action)
                for _, start, end, blade_down in legs:
                    recorder.leg(start, end, blade_down)
            if mirror:
                for _, start, end, blade_down in legs:
                    driver.run_leg(start, end, blade_down)
                apply_dumps(driver.sim, dumps, driver.env_index)
            else:
                reports += controller.run_legs(legs)
            obs, r, terminated, truncated, _ = env.step(action)
            steps, reward = steps + 1, reward + float(r)
            if recorder is not None:
                recorder.end_step()
            pose = observe()
            saved = recorder.save() if recorder is not None else None
        ok = True
    finally:
        if controller is not None and recorder is not None:
            controller.driver = driver
        if not driver.closed:
            try:
                driver.stop()
            except Exception:
                if ok:  # otherwise the episode's own error matters more
                    raise
    return EpisodeSummary(steps, pose, terminated, truncated, reward, saved, tuple(reports))


__all__ = ["EpisodeSummary", "run_episode"]
