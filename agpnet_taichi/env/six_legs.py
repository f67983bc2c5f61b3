"""The low-level planner of the paper's Fig. 5: an action (p, s) becomes six legs.

p is where the push ends and s where the next one starts, both world points for the machine's reference point
(the point the ego view is centred on). From the pose P0 the machine

1. turns in place to face p;
2. drives forward to p with the blade down (the only leg that grades);
3. reverses, blade up, back to where the push started;
4. turns to face s;
5. drives forward to s, blade up;
6. turns to face the piles (the scenario's working direction).

Batched: every array has one row per environment, and each leg is one ``SoilSim.drive`` call for all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEG_NAMES = ("face p", "push to p", "reverse", "face s", "drive to s", "face piles")
BLADE_DOWN = (False, True, False, False, False, False)


@dataclass(frozen=True)
class Leg:
    name: str
    start: np.ndarray
    """(B, 3) poses (x, y, yaw), m and rad."""
    end: np.ndarray
    blade_down: bool


def _heading(frm: np.ndarray, to: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Yaw from points ``frm`` to ``to``; ``keep`` where they coincide (no turn for a zero-length drive)."""
    d = to - frm
    same = np.hypot(d[:, 0], d[:, 1]) < 1e-9
    return np.where(same, keep, np.arctan2(d[:, 1], d[:, 0]))


def plan_action(pose: np.ndarray, p: np.ndarray, s: np.ndarray, face_yaw: np.ndarray) -> list[Leg]:
    """The six legs from ``pose`` (B, 3) for push destinations ``p`` (B, 2), next starts ``s`` (B, 2) and the
    final headings ``face_yaw`` (B,)."""
    pose = np.asarray(pose, np.float64)
    origin = pose[:, :2]
    to_p = _heading(origin, p, pose[:, 2])
    facing_p = np.column_stack([origin, to_p])
    at_p = np.column_stack([p, to_p])
    to_s = _heading(origin, s, to_p)
    facing_s = np.column_stack([origin, to_s])
    at_s = np.column_stack([s, to_s])
    facing_piles = np.column_stack([s, np.broadcast_to(face_yaw, to_s.shape)])
    poses = [pose, facing_p, at_p, facing_p, facing_s, at_s, facing_piles]
    return [Leg(name, poses[k], poses[k + 1], down) for k, (name, down) in enumerate(zip(LEG_NAMES, BLADE_DOWN))]
