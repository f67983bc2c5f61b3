"""Grading under uncertainty, after the authors' follow-up (AG2U): wrappers for noisy localization and noisy
height maps. Both are seeded: ``reset(seed=S)`` reseeds their own generator from S (and a tag of their own, so
that they draw independently of the environment), and without a seed they go on with the one they have.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from .env import GradingEnv


def _generator(seed: int | None, tag: int) -> np.random.Generator:
    return np.random.default_rng(None if seed is None else np.random.SeedSequence([seed, tag]))


def _nonnegative(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


class PoseNoise(gym.Wrapper):
    """The agent's localization is off by a Gaussian error, drawn anew for every observation: the view is cropped
    at the believed pose and the action's pixels are placed from it, while the legs run from the true pose."""

    def __init__(self, env: gym.Env, sigma_xy: float = 0.1, sigma_yaw_deg: float = 2.0, seed: int | None = None):
        super().__init__(env)
        _nonnegative("sigma_xy", sigma_xy)
        _nonnegative("sigma_yaw_deg", sigma_yaw_deg)
        if not isinstance(env.unwrapped, GradingEnv):
            raise ValueError(f"env must wrap a GradingEnv, got {type(env.unwrapped).__name__}")
        self.sigma = np.array([sigma_xy, sigma_xy, math.radians(sigma_yaw_deg)])
        self._rng = _generator(seed, 1)

    def _believe(self):
        core = self.env.unwrapped.core
        core.belief_error[:] = self._rng.normal(0.0, 1.0, (core.num_envs, 3)) * self.sigma
        return core.observe()[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._rng = _generator(seed, 1)
        return self._believe(), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        return self._believe(), reward, terminated, truncated, info


class HeightNoise(gym.ObservationWrapper):
    """Depth-camera noise on the height map: Gaussian noise of ``sigma`` metres on dH and holes (pixels with no
    reading, a share ``hole_rate`` of them) set to 0, as a missing reading is filled with the target grade."""

    def __init__(self, env: gym.Env, sigma: float = 0.01, hole_rate: float = 0.02, seed: int | None = None):
        super().__init__(env)
        _nonnegative("sigma", sigma)
        if not (isinstance(hole_rate, (int, float)) and 0 <= hole_rate <= 1):
            raise ValueError(f"hole_rate must be in [0, 1], got {hole_rate!r}")
        if not isinstance(env.unwrapped, GradingEnv):
            raise ValueError(f"env must wrap a GradingEnv, got {type(env.unwrapped).__name__}")
        self.sigma, self.hole_rate = sigma, hole_rate
        self._scale = 1.0 / env.unwrapped.config.observation.dh_range
        self._rng = _generator(seed, 2)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = _generator(seed, 2)
        return super().reset(seed=seed, options=options)

    def observation(self, obs: np.ndarray) -> np.ndarray:
        noisy = obs.copy()
        dh = noisy[0] + self._rng.normal(0.0, self.sigma * self._scale, noisy[0].shape)
        dh[self._rng.random(dh.shape) < self.hole_rate] = 0.0
        noisy[0] = np.clip(dh, -1.0, 1.0)
        return noisy.astype(np.float32)
