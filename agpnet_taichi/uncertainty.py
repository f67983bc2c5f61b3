"""Grading under uncertainty, after the authors' follow-up (AG2U): wrappers for noisy localization and noisy
height maps, for a ``GradingEnv`` (``PoseNoise``, ``HeightNoise``) and for a ``GradingVectorEnv``
(``VectorPoseNoise``, ``VectorHeightNoise``; env i draws exactly what the single-env wrapper reset with seed
S + i draws). All are seeded: ``reset(seed=S)`` reseeds their own generators from S (and a tag of their own, so
that they draw independently of the environment), and without a seed they go on with the ones they have.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from .env import GradingEnv, GradingVectorEnv

POSE_TAG, HEIGHT_TAG = 1, 2
"""The wrappers' tags in their generators' seed sequences."""


def _generator(seed: int | None, tag: int) -> np.random.Generator:
    return np.random.default_rng(None if seed is None else np.random.SeedSequence([seed, tag]))


def _nonnegative(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def _check_pose(sigma_xy: float, sigma_yaw_deg: float) -> np.ndarray:
    _nonnegative("sigma_xy", sigma_xy)
    _nonnegative("sigma_yaw_deg", sigma_yaw_deg)
    return np.array([sigma_xy, sigma_xy, math.radians(sigma_yaw_deg)])


def _check_height(sigma: float, hole_rate: float) -> None:
    _nonnegative("sigma", sigma)
    if not (isinstance(hole_rate, (int, float)) and 0 <= hole_rate < 1):
        raise ValueError(f"hole_rate must be in [0, 1), got {hole_rate!r}")


def _check_env(env, kind: type) -> None:
    if not isinstance(env.unwrapped, kind):
        raise ValueError(f"env must wrap a {kind.__name__}, got {type(env.unwrapped).__name__}")


def pose_errors(rngs, sigma: np.ndarray) -> np.ndarray:
    """(B, 3) believed-minus-true pose errors (x, y, yaw), one Gaussian draw per env from its generator."""
    return np.stack([rng.normal(0.0, 1.0, 3) for rng in rngs]) * sigma


def noisy_heights(obs: np.ndarray, rngs, sigma: float, hole_rate: float) -> np.ndarray:
    """Observations (B, C, rows, cols) with Gaussian noise of ``sigma`` (in units of dh_range) on dH and a share
    ``hole_rate`` of its pixels set to 0 (a missing reading, filled with the target grade); env k draws from
    ``rngs[k]``. The outside channel is untouched."""
    noisy = obs.copy()
    for k, rng in enumerate(rngs):
        dh = noisy[k, 0] + rng.normal(0.0, sigma, noisy[k, 0].shape)
        dh[rng.random(dh.shape) < hole_rate] = 0.0
        noisy[k, 0] = np.clip(dh, -1.0, 1.0)
    return noisy.astype(np.float32)


def _reseed(rngs: list, seed, options, tag: int) -> None:
    """Reseed the generators of the envs a vector reset reseeds: env i from S + i (or the i-th of a list of
    seeds), only the masked envs with ``options["reset_mask"]``; None keeps the generators."""
    if seed is None:
        return
    seeds = [int(seed) + i for i in range(len(rngs))] if isinstance(seed, (int, np.integer)) else list(seed)
    mask = (options or {}).get("reset_mask")
    for i, s in enumerate(seeds):
        if s is not None and (mask is None or mask[i]):
            rngs[i] = _generator(int(s), tag)


class PoseNoise(gym.Wrapper):
    """The agent's localization is off by a Gaussian error, drawn anew for every observation: the view is cropped
    at the believed pose and the action's pixels are placed from it, while the legs run from the true pose."""

    def __init__(self, env: gym.Env, sigma_xy: float = 0.1, sigma_yaw_deg: float = 2.0, seed: int | None = None):
        super().__init__(env)
        self.sigma = _check_pose(sigma_xy, sigma_yaw_deg)
        _check_env(env, GradingEnv)
        self._rngs = [_generator(seed, POSE_TAG)]

    def _believe(self):
        core = self.env.unwrapped.core
        core.belief_error[:] = pose_errors(self._rngs, self.sigma)
        return core.observe()[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._rngs = [_generator(seed, POSE_TAG)]
        return self._believe(), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        return self._believe(), reward, terminated, truncated, info


class HeightNoise(gym.ObservationWrapper):
    """Depth-camera noise on the height map: Gaussian noise of ``sigma`` metres on dH and holes (pixels with no
    reading, a share ``hole_rate`` of them) set to 0, as a missing reading is filled with the target grade."""

    def __init__(self, env: gym.Env, sigma: float = 0.01, hole_rate: float = 0.02, seed: int | None = None):
        super().__init__(env)
        _check_height(sigma, hole_rate)
        _check_env(env, GradingEnv)
        self.sigma, self.hole_rate = sigma, hole_rate
        self._scale = 1.0 / env.unwrapped.config.observation.dh_range
        self._rngs = [_generator(seed, HEIGHT_TAG)]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rngs = [_generator(seed, HEIGHT_TAG)]
        return super().reset(seed=seed, options=options)

    def observation(self, obs: np.ndarray) -> np.ndarray:
        return noisy_heights(obs[None], self._rngs, self.sigma * self._scale, self.hole_rate)[0]


class VectorPoseNoise(gym.vector.VectorWrapper):
    """``PoseNoise`` for a ``GradingVectorEnv``: every env's belief is drawn anew for every observation from the
    env's own generator (``reset(seed=S)``: env i from S + i). Envs frozen in DISABLED mode draw too, so their
    repeated observation moves with the belief (the evaluation reads none of it)."""

    def __init__(self, env, sigma_xy: float = 0.1, sigma_yaw_deg: float = 2.0, seed: int | None = None):
        self.sigma = _check_pose(sigma_xy, sigma_yaw_deg)
        _check_env(env, GradingVectorEnv)
        super().__init__(env)
        self._rngs = [_generator(None, POSE_TAG) for _ in range(env.num_envs)]
        _reseed(self._rngs, seed, None, POSE_TAG)

    def _believe(self):
        core = self.env.unwrapped.core
        core.belief_error[:] = pose_errors(self._rngs, self.sigma)
        return core.observe()

    def reset(self, *, seed=None, options: dict | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        _reseed(self._rngs, seed, options, POSE_TAG)
        return self._believe(), info

    def step(self, actions):
        _, reward, terminated, truncated, info = self.env.step(actions)
        return self._believe(), reward, terminated, truncated, info


class VectorHeightNoise(gym.vector.VectorWrapper):
    """``HeightNoise`` for a ``GradingVectorEnv``: the noise and holes of env i from its own generator, on the
    observations a step or reset returns (not on ``final_obs``, the end of an episode the agent no longer acts
    on)."""

    def __init__(self, env, sigma: float = 0.01, hole_rate: float = 0.02, seed: int | None = None):
        _check_height(sigma, hole_rate)
        _check_env(env, GradingVectorEnv)
        super().__init__(env)
        self.sigma, self.hole_rate = sigma, hole_rate
        self._scale = 1.0 / env.unwrapped.core.config.observation.dh_range
        self._rngs = [_generator(None, HEIGHT_TAG) for _ in range(env.num_envs)]
        _reseed(self._rngs, seed, None, HEIGHT_TAG)

    def _noisy(self, obs: np.ndarray) -> np.ndarray:
        return noisy_heights(obs, self._rngs, self.sigma * self._scale, self.hole_rate)

    def reset(self, *, seed=None, options: dict | None = None):
        _reseed(self._rngs, seed, options, HEIGHT_TAG)
        obs, info = self.env.reset(seed=seed, options=options)
        return self._noisy(obs), info

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        return self._noisy(obs), reward, terminated, truncated, info
