"""The paper's multi-objective reward, R = l_v f_v - l_t f_t + l_h f_h + l_d 1[done] - l_f 1[failed]
- l_u 1[unfinished].

The last term is the paper's "if not accomplished, the agent receives a large negative reward": it comes once,
on the action at which the episode is truncated (``max_actions`` or ``max_time``) without being done. The paper
leaves the f-functions to tuning; here they are differences of the grading metrics, scaled, so that the rewards
of an episode telescope: their sum is the same formula applied to the initial and final states
(``episode_return``), whatever the path.
- f_v: volume above the target removed by the action (m^3) / ``volume_scale``;
- f_t: the action's duration (s) / ``time_scale``;
- f_h: mean height above the target removed by the action (m) / ``height_scale``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RewardConfig:
    volume: float = 1.0
    """l_v, weight of the volume removed."""
    time: float = 1.0
    """l_t, weight of the time spent."""
    height: float = 1.0
    """l_h, weight of the mean height removed."""
    done: float = 10.0
    """l_d, bonus when the task is done (see ``done_fraction``)."""
    failed: float = 10.0
    """l_f, penalty when an action fails (a way-point outside the site)."""
    unfinished: float = 5.0
    """l_u, penalty when the episode is truncated (``max_actions`` or ``max_time``) before the task is done; 0
    turns it off. The paper gives no value: 5 is the order of a whole episode's return (SnP's is 8-9 on the
    default site, the done bonus included) and below l_f, so that leaving the site stays the worst way to end
    an episode that will not finish (docs/mdp.md)."""
    volume_scale: float = 1.0
    """m^3 that count as 1 in f_v."""
    time_scale: float = 60.0
    """s that count as 1 in f_t."""
    height_scale: float = 0.1
    """m that count as 1 in f_h."""
    done_fraction: float = 0.05
    """The task is done when the volume left above the target is at most this share of the soil to grade (the
    volume above the target at the start plus what the dumper dropped), once the dumper is through: 0.05 means
    95 % of it graded. A share, not a volume, so that it means the same on a 6 m and on a 30 m site."""
    grade_tolerance: float = 0.01
    """Soil up to this height (m) above the target counts as graded: the volume and mean height left are
    measured above H_des + grade_tolerance. Finished-grade specifications allow 1-3 cm; without a tolerance,
    the millimetre films that slippage and spilled particles leave over tens of square metres would count."""

    def __post_init__(self) -> None:
        for name in ("volume", "time", "height", "done", "failed", "unfinished"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"reward.{name} must be a finite number >= 0, got {value!r}")
        if not (isinstance(self.grade_tolerance, (int, float)) and math.isfinite(self.grade_tolerance)
                and 0 <= self.grade_tolerance <= 1):
            raise ValueError(f"reward.grade_tolerance must be a finite number in [0, 1] (m), got "
                             f"{self.grade_tolerance!r}")
        if not (isinstance(self.done_fraction, (int, float)) and math.isfinite(self.done_fraction)
                and 0 < self.done_fraction < 1):
            raise ValueError(f"reward.done_fraction must be a number in (0, 1), got {self.done_fraction!r}")
        for name in ("volume_scale", "time_scale", "height_scale"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"reward.{name} must be a finite number > 0, got {value!r}")

    def step(self, volume_before, volume_after, height_before, height_after, duration, done, failed,
             unfinished=False):
        """The reward of one action (arrays or scalars, one per environment); ``unfinished``: the action
        truncates the episode before the task is done."""
        f_v = (np.asarray(volume_before) - volume_after) / self.volume_scale
        f_t = np.asarray(duration) / self.time_scale
        f_h = (np.asarray(height_before) - height_after) / self.height_scale
        return (self.volume * f_v - self.time * f_t + self.height * f_h + self.done * np.asarray(done, float)
                - self.failed * np.asarray(failed, float) - self.unfinished * np.asarray(unfinished, float))

    def episode_return(self, volume_first, volume_last, height_first, height_last, total_time, done, failed,
                       unfinished=False):
        """The sum of an episode's rewards, from its first and last states alone (``unfinished``: it was
        truncated before the task was done)."""
        return self.step(volume_first, volume_last, height_first, height_last, total_time, done, failed,
                         unfinished)
