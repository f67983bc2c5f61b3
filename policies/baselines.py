"""Sanity baselines: a uniformly random policy and a greedy nearest-pile policy."""

from __future__ import annotations

import numpy as np

from .snp import Geometry, SnPConfig, detect_piles, nearest_pile_pixel


class RandomPolicy:
    """Both pixels uniformly at random over the view: row r from ``rngs[r]`` where ``act`` is given one numpy
    generator per row (``rollout.run_episodes`` gives each episode its own: ``episode_rngs``), else from the
    policy's own seeded generator."""

    name = "random"
    episode_rngs = True

    def __init__(self, env_config, seed: int = 0):
        self.pixels = env_config.observation.pixels
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray, rngs=None) -> np.ndarray:
        rngs = [self.rng] * len(obs) if rngs is None else rngs
        if len(rngs) != len(obs):
            raise ValueError(f"rngs must hold one generator per row ({len(obs)}), got {len(rngs)}")
        return np.array([rng.integers(0, self.pixels, size=2, dtype=np.int64) for rng in rngs]).reshape(-1, 2)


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
        nearest = nearest_pile_pixel(labels, n, obs, g)
        return (max(here - g.cols, 0) if nearest is None else nearest), here
