"""Grading under uncertainty, after the authors' follow-up (AG2U): wrappers for noisy localization and noisy
height maps, for a ``GradingEnv`` (``PoseNoise``, ``HeightNoise``) and for a ``GradingVectorEnv``
(``VectorPoseNoise``, ``VectorHeightNoise``; env i draws exactly what the single-env wrapper reset with seed
S + i draws). All are seeded: ``reset(seed=S)`` reseeds their own generators from S (and a tag of their own, so
that they draw independently of the environment), and without a seed they go on with the ones they have.

``NoiseConfig`` is the one description of a noise setting that the commands share (``--pose-noise``,
``--height-noise``): it validates itself, goes to and from JSON, and wraps an env or a vector env (``wrap``,
``wrap_vector``). Every command that steps an env under noise (``rollout.run_episodes`` for evaluate, collect and
reproduce; PPO in ``policies.train``) goes through these wrappers, so the noise is drawn in one place.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from ..checks import is_number
from .grading import GradingEnv, GradingVectorEnv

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


def _reset_envs(num_envs: int, options) -> np.ndarray:
    """The envs a vector reset starts anew: all, or the masked ones with ``options["reset_mask"]``."""
    mask = (options or {}).get("reset_mask")
    return np.arange(num_envs) if mask is None else np.flatnonzero(mask)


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

    def _believe(self, envs=None):
        """New beliefs for ``envs`` (default all), then every env's observation at its belief: an env that a
        masked reset leaves alone keeps its belief and its observation, as it would on its own."""
        core = self.env.unwrapped.core
        envs = np.arange(self.num_envs) if envs is None else envs
        core.belief_error[envs] = pose_errors([self._rngs[i] for i in envs], self.sigma)
        return core.observe()

    def reset(self, *, seed=None, options: dict | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        _reseed(self._rngs, seed, options, POSE_TAG)
        return self._believe(_reset_envs(self.num_envs, options)), info

    def step(self, actions):
        _, reward, terminated, truncated, info = self.env.step(actions)
        return self._believe(), reward, terminated, truncated, info

    def save_state(self) -> dict:
        """The env's state plus the generators and the beliefs (the next action's pixels are placed from them),
        so that a resumed run (``policies.ppo``) draws on as an uninterrupted one."""
        core = self.env.unwrapped.core
        return {**self.env.save_state(), "pose_noise": {"rngs": [r.bit_generator.state for r in self._rngs],
                                                        "belief_error": core.belief_error.copy()}}

    def restore_state(self, state: dict) -> None:
        own = state["pose_noise"]
        self.env.restore_state({k: v for k, v in state.items() if k != "pose_noise"})
        for r, saved in zip(self._rngs, own["rngs"]):
            r.bit_generator.state = saved
        self.env.unwrapped.core.belief_error[:] = own["belief_error"]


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
        self._obs: np.ndarray | None = None
        """The noisy observations last returned: a masked reset returns them again for the envs it leaves alone,
        rather than drawing new noise for them (which a single env, not reset, would not draw)."""

    def _noisy(self, obs: np.ndarray, envs=None) -> np.ndarray:
        envs = np.arange(self.num_envs) if envs is None or self._obs is None else envs
        out = obs.astype(np.float32) if self._obs is None else self._obs.copy()
        out[envs] = noisy_heights(obs[envs], [self._rngs[i] for i in envs], self.sigma * self._scale,
                                  self.hole_rate)
        self._obs = out
        return out.copy()

    def reset(self, *, seed=None, options: dict | None = None):
        _reseed(self._rngs, seed, options, HEIGHT_TAG)
        obs, info = self.env.reset(seed=seed, options=options)
        return self._noisy(obs, _reset_envs(self.num_envs, options)), info

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        return self._noisy(obs), reward, terminated, truncated, info

    def save_state(self) -> dict:
        """The env's state plus the generators and the observations last returned."""
        return {**self.env.save_state(), "height_noise": {
            "rngs": [r.bit_generator.state for r in self._rngs], "obs": None if self._obs is None else self._obs.copy()}}

    def restore_state(self, state: dict) -> None:
        own = state["height_noise"]
        self.env.restore_state({k: v for k, v in state.items() if k != "height_noise"})
        for r, saved in zip(self._rngs, own["rngs"]):
            r.bit_generator.state = saved
        self._obs = None if own["obs"] is None else own["obs"].copy()


FLAGS = {"pose_sigma_xy": "--pose-noise SIGMA_XY", "pose_sigma_yaw_deg": "--pose-noise SIGMA_YAW_DEG",
         "height_sigma": "--height-noise SIGMA", "hole_rate": "--height-noise HOLE_RATE"}
"""The command-line flag (and its argument) of each ``NoiseConfig`` field, for the error messages."""


@dataclass(frozen=True)
class NoiseConfig:
    """A noise setting: localization error (``PoseNoise``) and depth-camera error (``HeightNoise``); all zero,
    the default, is no noise (``wrap`` then returns the env itself). Validates itself: every level a finite
    number >= 0, the hole rate in [0, 1); a refusal names the field and its flag."""

    pose_sigma_xy: float = 0.0
    """Standard deviation of the believed position's error along x and along y (m)."""
    pose_sigma_yaw_deg: float = 0.0
    """Standard deviation of the believed heading's error (degrees)."""
    height_sigma: float = 0.0
    """Standard deviation of the depth noise on dH (m)."""
    hole_rate: float = 0.0
    """Share of the view's pixels with no reading (set to the target grade), in [0, 1)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (is_number(value) and value >= 0):
                raise ValueError(f"{f.name} ({FLAGS[f.name]}) must be a finite number >= 0, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.hole_rate >= 1:
            raise ValueError(f"hole_rate ({FLAGS['hole_rate']}) must be in [0, 1), got {self.hole_rate!r}")

    @property
    def pose(self) -> bool:
        """Whether there is localization noise."""
        return self.pose_sigma_xy > 0 or self.pose_sigma_yaw_deg > 0

    @property
    def height(self) -> bool:
        """Whether there is depth noise or holes."""
        return self.height_sigma > 0 or self.hole_rate > 0

    @property
    def active(self) -> bool:
        return self.pose or self.height

    def flags(self) -> list[str]:
        """The flags that set this noise (``--pose-noise``, ``--height-noise``), for error messages."""
        return [flag for flag, on in (("--pose-noise", self.pose), ("--height-noise", self.height)) if on]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data) -> NoiseConfig:
        """From ``to_dict``'s form; None (a file written before noise settings were recorded, when no command
        could add noise) is no noise. Unknown keys are refused."""
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise ValueError(f"noise must be a dict of {[f.name for f in dataclasses.fields(cls)]} or None, got "
                             f"{data!r}")
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"noise has fields NoiseConfig does not know: {unknown}")
        return cls(**data)

    def scaled(self, factor: float) -> NoiseConfig:
        """Every level times ``factor`` (>= 0), the hole rate capped just under 1 (the noise-level sweep)."""
        if not (isinstance(factor, (int, float)) and not isinstance(factor, bool) and math.isfinite(factor)
                and factor >= 0):
            raise ValueError(f"factor must be a finite number >= 0, got {factor!r}")
        return NoiseConfig(self.pose_sigma_xy * factor, self.pose_sigma_yaw_deg * factor, self.height_sigma * factor,
                           min(self.hole_rate * factor, 0.99))

    def describe(self) -> str:
        """A short human-readable form: ``"pose 0.25 m / 5°, depth 0.03 m, holes 5 %"`` or ``"no noise"``."""
        parts = []
        if self.pose:
            parts.append(f"pose {self.pose_sigma_xy:g} m / {self.pose_sigma_yaw_deg:g}°")
        if self.height:
            parts.append(f"depth {self.height_sigma:g} m, holes {100 * self.hole_rate:g} %")
        return ", ".join(parts) or "no noise"

    def wrap(self, env: gym.Env, seed: int | None = None) -> gym.Env:
        """``env`` (a ``GradingEnv``) under this noise: ``HeightNoise(PoseNoise(env))``, each only where its levels
        are not all zero. The pose wrapper is inside, since it observes anew and the depth noise goes on what it
        observes."""
        if self.pose:
            env = PoseNoise(env, self.pose_sigma_xy, self.pose_sigma_yaw_deg, seed)
        if self.height:
            env = HeightNoise(env, self.height_sigma, self.hole_rate, seed)
        return env

    def wrap_vector(self, venv, seed: int | None = None):
        """``venv`` (a ``GradingVectorEnv``) under this noise, as ``wrap`` does it for a single env."""
        if self.pose:
            venv = VectorPoseNoise(venv, self.pose_sigma_xy, self.pose_sigma_yaw_deg, seed)
        if self.height:
            venv = VectorHeightNoise(venv, self.height_sigma, self.hole_rate, seed)
        return venv


NO_NOISE = NoiseConfig()


def noise_of(value) -> NoiseConfig:
    """``value`` as a NoiseConfig: None is no noise; anything but a NoiseConfig is refused."""
    if value is None:
        return NO_NOISE
    if not isinstance(value, NoiseConfig):
        raise ValueError(f"noise must be a NoiseConfig or None, got {type(value).__name__}")
    return value
