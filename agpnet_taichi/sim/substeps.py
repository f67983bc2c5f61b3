"""A leg: the dozer drives from one pose to another, cut into blade sub-steps of at most one cell.

Poses are (x, y, yaw) of the machine's reference point, in metres and radians, yaw from +x towards +y. Along a
leg, position and yaw are interpolated linearly (a pure turn when the positions are equal, a straight drive when
the yaws are). The blade grades only when it is down and the machine drives forward; everything else (turns,
reversing, driving with the blade up) takes time from the machine's constant speeds and moves no soil.
This planner is shared by both backends, so they sweep exactly the same cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..kernels.types import (BLADE_COLUMNS, COL_ACTIVE, COL_ADVANCE, COL_CX, COL_CY, COL_FX, COL_FY, COL_REF_X,
                             COL_REF_Y)
from .config import SimConfig

SIDE_MARGIN_CELLS = 3


@dataclass(frozen=True)
class LegPlan:
    substeps: np.ndarray
    """(n, B, 8) float32 blade table rows per sub-step, their columns ``kernels.types.COL_*``: the blade's centre,
    the heading, the advance, the reference point and whether the env's blade works."""
    windows: np.ndarray
    """(n, B, 4) int32 cell windows [i0, i1, j0, j1) around the blade per sub-step."""
    extent: tuple[int, int]
    """Common (rows, columns) loop extent of all windows."""
    leg_window: np.ndarray
    """(B, 4) int32 union of an env's windows over the leg; empty for envs that do not grade."""
    grading: np.ndarray
    """(B,) bool: the env's blade grades on this leg."""
    distance: np.ndarray
    """(B,) distance travelled (m)."""
    fixed_time: np.ndarray
    """(B,) time (s) of everything but the graded distance: turning, and driving when not grading."""


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def blade_windows(config: SimConfig, cx, cy, fx, fy) -> np.ndarray:
    """Cell windows (..., 4) that hold the blade, its wall and its load, clamped to the site."""
    dx = config.cell_size
    half = config.machine.blade.width / 2 + config.machine.blade.height / math.tan(config.repose_angle) \
        + SIDE_MARGIN_CELLS * dx
    ahead, behind = config.load_length + 2 * dx, 3 * dx
    xs, ys = [], []
    for a in (-behind, ahead):
        for s in (-half, half):
            xs.append(cx + a * fx - s * fy)
            ys.append(cy + a * fy + s * fx)
    xs, ys = np.stack(xs), np.stack(ys)
    nrow, ncol = config.shape
    i0 = np.clip(np.floor(ys.min(0) / dx), 0, nrow).astype(np.int32)
    i1 = np.clip(np.ceil(ys.max(0) / dx) + 1, 0, nrow).astype(np.int32)
    j0 = np.clip(np.floor(xs.min(0) / dx), 0, ncol).astype(np.int32)
    j1 = np.clip(np.ceil(xs.max(0) / dx) + 1, 0, ncol).astype(np.int32)
    return np.stack([i0, i1, j0, j1], axis=-1)


def plan_leg(config: SimConfig, start: np.ndarray, end: np.ndarray, blade_down: bool) -> LegPlan:
    """Sub-steps of the leg from ``start`` to ``end`` (both (B, 3), validated by the caller)."""
    m = config.machine
    disp = end[:, :2] - start[:, :2]
    distance = np.hypot(disp[:, 0], disp[:, 1])
    dyaw = wrap_angle(end[:, 2] - start[:, 2])
    forward = (disp[:, 0] * np.cos(start[:, 2]) + disp[:, 1] * np.sin(start[:, 2])) >= 0
    grading = bool(blade_down) & forward & (distance > 1e-9)
    turn_time = np.abs(dyaw) / m.turn_rate
    drive_time = distance / np.where(forward, m.forward_speed, m.reverse_speed)
    fixed_time = turn_time + np.where(grading, 0.0, drive_time)

    # Each env takes ceil(distance / dx) sub-steps of its own, whatever the others do, so an env's result does
    # not depend on the batch it runs in; envs with shorter legs idle through the last sub-steps.
    steps = np.where(grading, np.ceil(distance / config.cell_size), 0).astype(np.int64)
    n = int(steps.max()) if grading.any() else 0
    num_envs = start.shape[0]
    k = np.arange(1, n + 1)[:, None]
    active = (k <= steps[None, :]) & grading[None, :]
    t = np.minimum(k, steps[None, :]) / np.maximum(steps, 1)[None, :]
    x = start[None, :, 0] + t * disp[None, :, 0]
    y = start[None, :, 1] + t * disp[None, :, 1]
    yaw = start[None, :, 2] + t * dyaw[None, :]
    fx, fy = np.cos(yaw), np.sin(yaw)
    cx, cy = x + m.blade_offset * fx, y + m.blade_offset * fy
    advance = np.broadcast_to(distance / np.maximum(steps, 1), (n, num_envs))
    substeps = np.zeros((n, num_envs, BLADE_COLUMNS), np.float32)
    for column, value in ((COL_CX, cx), (COL_CY, cy), (COL_FX, fx), (COL_FY, fy), (COL_ADVANCE, advance),
                          (COL_REF_X, x), (COL_REF_Y, y), (COL_ACTIVE, active)):
        substeps[..., column] = value
    windows = blade_windows(config, cx, cy, fx, fy)
    windows[~active] = 0
    if n:
        extent = (int((windows[..., 1] - windows[..., 0]).max()), int((windows[..., 3] - windows[..., 2]).max()))
        big = np.iinfo(np.int32).max
        leg_window = np.stack([np.where(active, windows[..., 0], big).min(0), windows[..., 1].max(0),
                               np.where(active, windows[..., 2], big).min(0), windows[..., 3].max(0)],
                              axis=-1).astype(np.int32)
        leg_window[~grading] = 0
    else:
        extent, leg_window = (0, 0), np.zeros((num_envs, 4), np.int32)
    return LegPlan(substeps, np.ascontiguousarray(windows), extent, leg_window, grading, distance, fixed_time)
