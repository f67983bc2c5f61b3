"""An episode as a record: what a policy saw, did and got, kept for the evaluation table, the figures and the
expert dataset. ``rollout.run_episodes`` makes them; ``dataset`` stores them."""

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
    to_grade: float = 0.0
    """The soil to grade (m^3): the volume above the target at the start plus what the dumper dropped."""
    true_observations: np.ndarray | None = None
    """(T, C, rows, cols) float32: what each observation would have been without noise (the view at the true
    pose, without depth noise), when recorded (``run_episodes(record_true=True)``): a privileged expert's input
    for DAgger under noise (``collect.relabel``)."""

    @property
    def graded_share(self) -> float:
        """The share of the soil to grade that no longer stands above the target: 1 - volume / to_grade."""
        return 1.0 - self.volume / self.to_grade if self.to_grade > 0 else 1.0

    @property
    def length(self) -> int:
        return len(self.actions)

    def metrics(self) -> dict[str, float]:
        """The paper's four metrics and whether the episode was done."""
        return {"volume": self.volume, "height": self.height, "time": self.time, "reward": self.total_reward,
                "done_rate": float(self.done)}


__all__ = ["Episode"]
