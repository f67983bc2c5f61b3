"""Sanity baselines: a uniformly random policy and a greedy nearest-pile policy."""

from __future__ import annotations

import math

import numpy as np

from .snp import Geometry, SnPConfig, detect_piles, soil_map


class RandomPolicy:
    """Both pixels uniformly at random over the view, from its own seeded generator."""

    name = "random"

    def __init__(self, env_config, seed: int = 0):
        self.pixels = env_config.observation.pixels
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.integers(0, self.pixels, size=(len(obs), 2), dtype=np.int64)


class GreedyPolicy:
    """Push to the nearest detected pile's centroid (its soil-weighted centre), then start the next push from
    where the machine is: no lanes, no room budget, no choice of direction beyond "towards the pile"."""

    name = "greedy"

    def __init__(self, env_config, config: SnPConfig | None = None):
        self.geometry = Geometry.of(env_config)
        self.config = SnPConfig() if config is None else config

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.array([self.act_one(o) for o in np.asarray(obs)], np.int64).reshape(len(obs), 2)

    def act_one(self, obs: np.ndarray) -> tuple[int, int]:
        g = self.geometry
        labels, n = detect_piles(obs, g, self.config)
        here = g.index(*g.dozer_pixel)
        if n == 0:
            return max(here - g.cols, 0), here
        dh, _ = soil_map(obs, g)
        weight = np.clip(dh, 0, None)
        rows, cols = np.mgrid[0 : g.rows, 0 : g.cols] + 0.5
        best, best_d = here, math.inf
        for k in range(1, n + 1):
            w = np.where(labels == k, weight, 0.0)
            r, c = (rows * w).sum() / w.sum(), (cols * w).sum() / w.sum()
            d = math.hypot(r - g.dozer[0], c - g.dozer[1])
            if d < best_d:
                best, best_d = g.index(min(int(r), g.rows - 1), min(int(c), g.cols - 1)), d
        return best, here
