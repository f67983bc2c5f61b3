"""The lightweight backend: the paper-level model in numpy, a readable reference and a speed baseline.

Gaussian piles on a height field; a forward blade-down leg moves the soil above the target in the swept cells
one cell ahead, sub-step by sub-step, so the load rides in front of the blade and is left where the leg ends.
No slippage, no particles, no track limit on the cutting edge, constant speeds. Heights are integer quanta as
in the Taichi backend, so both conserve mass exactly and can be compared cell by cell.
"""

from __future__ import annotations

import numpy as np

from ..config import SimConfig
from ..legs import LegPlan
from ..piles import Stamp


class LightBackend:
    name = "light"
    arch = "numpy"

    def __init__(self, config: SimConfig, num_envs: int):
        self.config = config
        self.num_envs = num_envs
        self.h = np.zeros((num_envs, *config.shape), np.int64)
        self.target = np.zeros_like(self.h)

    def set_quanta(self, q: np.ndarray, envs: np.ndarray) -> None:
        self.h[envs] = q

    def get_quanta(self) -> np.ndarray:
        return self.h.astype(np.int32)

    def set_target(self, q: np.ndarray, envs: np.ndarray) -> None:
        self.target[envs] = q

    def get_target(self) -> np.ndarray:
        return self.target.astype(np.int32)

    def particle_state(self) -> dict:
        return {}

    def load_particle_state(self, s: dict) -> None:
        pass

    def add_stamps(self, stamps: list[Stamp], envs: np.ndarray) -> None:
        for s, b in zip(stamps, envs):
            self.h[b, s.row: s.row + s.quanta.shape[0], s.col: s.col + s.quanta.shape[1]] += s.quanta

    def sum_quanta(self) -> np.ndarray:
        return self.h.sum(axis=(1, 2))

    def particle_quanta(self) -> np.ndarray:
        return np.zeros(self.num_envs, np.int64)

    def sum_above(self, target_q: np.ndarray | None, offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
        excess = np.maximum(self.h - (self.target if target_q is None else target_q) - offset, 0)
        return excess.sum(axis=(1, 2)), (excess > 0).sum(axis=(1, 2)).astype(np.int64)

    def max_slope(self) -> np.ndarray:
        h = self.h
        d = [np.abs(np.diff(h, axis=2)).max(axis=(1, 2), initial=0),
             np.abs(np.diff(h, axis=1)).max(axis=(1, 2), initial=0),
             np.abs(h[:, 1:, 1:] - h[:, :-1, :-1]).max(axis=(1, 2), initial=0) / np.sqrt(2),
             np.abs(h[:, 1:, :-1] - h[:, :-1, 1:]).max(axis=(1, 2), initial=0) / np.sqrt(2)]
        return np.max(d, axis=0).astype(np.float32)

    def observe(self, poses: np.ndarray, obs_config) -> np.ndarray:
        """The ego-centric observation (B, 2, m >> N, n >> N) float32 at poses (B, 3), in numpy (the
        reference implementation of the Taichi kernel)."""
        from ..observation import observe_numpy

        return observe_numpy(self.h, self.target, poses, obs_config, self.config.cell_size, self.config.quantum)

    def settle(self, max_sweeps: int, window=None) -> int:
        return 0  # the paper's model has no slippage

    def drive(self, plan: LegPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        before = self.h.copy()
        envs = np.flatnonzero(plan.grading)
        for k in range(plan.substeps.shape[0]):
            self._substep(envs, plan.substeps[k][envs].astype(np.float64), plan.windows[k][envs], plan.extent)
        elapsed = np.where(plan.grading, plan.distance / self.config.machine.forward_speed, 0.0)
        moved = np.abs(self.h - before).sum(axis=(1, 2)) // 2
        return elapsed, moved, np.zeros(self.num_envs, np.int64)

    def _substep(self, envs: np.ndarray, blade: np.ndarray, win: np.ndarray, extent: tuple[int, int]) -> None:
        """Move the soil above the target in the band the blade swept, (-advance, 0], one cell ahead: the same
        cells and the same targets as the Taichi backend's cut."""
        dx, half = self.config.cell_size, self.config.machine.blade.width / 2
        nrow, ncol = self.config.shape
        ii = win[:, 0, None, None] + np.arange(extent[0])[None, :, None]
        jj = win[:, 2, None, None] + np.arange(extent[1])[None, None, :]
        valid = (ii < win[:, 1, None, None]) & (jj < win[:, 3, None, None])
        ii, jj = np.minimum(ii, nrow - 1), np.minimum(jj, ncol - 1)
        bb = np.broadcast_to(envs[:, None, None], ii.shape)
        cx, cy, fx, fy, d = (blade[:, n, None, None] for n in range(5))
        v, u = _blade_frame(cx, cy, fx, fy, ii, jj, dx)
        band = valid & (np.abs(u) <= half) & (-d < v) & (v <= 0)
        ti_ = np.clip(np.floor((cy + u * fx + dx * fy) / dx), 0, nrow - 1).astype(np.int64)
        tj = np.clip(np.floor((cx - u * fy + dx * fx) / dx), 0, ncol - 1).astype(np.int64)
        tv, tu = _blade_frame(cx, cy, fx, fy, ti_, tj, dx)
        band &= ~((np.abs(tu) <= half) & (-d < tv) & (tv <= 0))  # at the border the cell ahead may be in the band
        cut = np.where(band, np.maximum(self.h[bb, ii, jj] - self.target[bb, ii, jj], 0), 0)
        np.subtract.at(self.h, (bb, ii, jj), cut)
        np.add.at(self.h, (bb, ti_, tj), cut)


def _blade_frame(cx, cy, fx, fy, i, j, dx):
    """(v, u) of cell centres (i, j): distance ahead of the cutting edge and to the side of its centre."""
    px, py = (j + 0.5) * dx - cx, (i + 0.5) * dx - cy
    return px * fx + py * fy, -px * fy + py * fx
