"""Episodes: what a policy did in the environment, kept for the evaluation table, the figures and the dataset."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Episode:
    """One finished episode. Index t runs over the actions taken (T of them)."""

    policy: str
    scenario: str
    seed: int
    """The episode was reset with this seed (``GradingEnv.reset(seed=seed)`` replays it)."""
    observations: np.ndarray
    """(T, C, rows, cols) float32: the observation each action was chosen from."""
    actions: np.ndarray
    """(T, 2) int64: the actions (p, s)."""
    rewards: np.ndarray
    """(T,) float64."""
    poses: np.ndarray
    """(T + 1, 3): the dozer's pose (x, y, yaw) before each action and after the last."""
    trajectory: np.ndarray
    """(K, 3): every pose the legs passed through, in order (``info["trajectory"]`` at the end)."""
    volume: float
    """Volume left above the target at the end (m^3)."""
    height: float
    """Mean height left above the target at the end (m)."""
    time: float
    """Machine time of the episode (s)."""
    total_reward: float
    done: bool
    """The volume above the target fell under the tolerance."""
    failed: bool
    """An action left the site."""
    truncated: bool
    volume_first: float
    height_first: float
    maps: np.ndarray | None = None
    """(T + 1, H, W) float32 dH = H - H_des before each action and at the end, when recorded."""
    target_zone: np.ndarray | None = None
    """(H, W) bool: where the target lies above the natural ground (the area to build), when recorded."""

    @property
    def length(self) -> int:
        return len(self.actions)

    def metrics(self) -> dict[str, float]:
        """The paper's four metrics and whether the episode was done."""
        return {"volume": self.volume, "height": self.height, "time": self.time, "reward": self.total_reward,
                "done_rate": float(self.done)}
