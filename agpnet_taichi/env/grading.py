"""``GradingEnv``: the grading MDP of the paper's section III as a Gymnasium environment.

- Observation: the ego-centric view of dH = H - H_des around the dozer, rotated into its frame and down-sampled
  (``agpnet_taichi.sim.observation``): float32 (2, m / 2^N, n / 2^N); channel 0 is dH / dh_range clipped to
  [-1, 1], channel 1 the share of the pixel outside the site.
- Action: ``MultiDiscrete([P, P])``, two pixels of the view: p, where the push ends, and s, where the next one
  starts. The planner (``agpnet_taichi.env.six_legs``) runs them as six legs on the soil simulator.
- Reward: the paper's R = l_v f_v - l_t f_t + l_h f_h + l_d 1[done] - l_f 1[failed], less l_u at a truncation
  before the task is done (``agpnet_taichi.env.reward``).
- Termination: done when the volume above the target is at most ``reward.done_fraction`` of the soil to grade
  (``to_grade``: the volume above the target at the start plus what the dumper has dropped) and the dumper has
  dropped all its loads; failed when p or s lies outside the site (the action is not run). Truncation: at
  ``max_actions`` actions or ``max_time`` seconds. The volume and height left are measured above H_des plus
  ``reward.grade_tolerance``.
- ``info``: the paper's four metrics (``volume`` left above the target in m^3, mean ``height`` left in m,
  ``time`` in s, ``total_reward``), plus ``legs`` (name, start, end, blade) of the last action, ``trajectory``
  (the list of (3,) poses the episode's legs passed through), and ``done``, ``failed``, ``to_grade``.

Randomness comes only from ``self.np_random`` (seeded by ``reset(seed=...)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from ..checks import is_int
from ..sim import SoilSim
from ..sim.config import SimConfig
from ..sim.observation import ObservationConfig, pixel_centres
from .reward import RewardConfig
from .scenarios import ScenarioConfig, apply_scenarios, make_scenario, scenario_names
from .six_legs import plan_action


DEFAULT_SITE = (128, 192)
"""(rows along y, columns along x) of the default site, in 5 cm cells."""
DEFAULT_VIEW = (192, 192)
"""(rows, columns) of the default ego view, in site cells."""


@dataclass(frozen=True)
class EnvConfig:
    """Everything an episode depends on; every part validates itself."""

    sim: SimConfig = field(default_factory=lambda: SimConfig.small_dozer(shape=DEFAULT_SITE))
    """The site and the machine; by default 6.4 m across (y) and 9.6 m long (x) at 5 cm cells, so that the
    soil pushed ahead has room to fill beyond the last row of piles."""
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    observation: ObservationConfig = field(default_factory=lambda: ObservationConfig(view=DEFAULT_VIEW))
    """The ego view; by default 192 x 192 cells (9.6 m, 24 x 24 pixels of 40 cm), enough to see the whole
    default site from most poses, so that the expert and the learners see the soil left at its sides."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    max_actions: int = 40
    """Truncate after this many actions."""
    max_time: float = 1800.0
    """Truncate once the machine has worked this long (s)."""

    def __post_init__(self) -> None:
        if not (isinstance(self.max_actions, int) and self.max_actions >= 1):
            raise ValueError(f"max_actions must be an integer >= 1, got {self.max_actions!r}")
        if not (isinstance(self.max_time, (int, float)) and math.isfinite(self.max_time) and self.max_time > 0):
            raise ValueError(f"max_time must be a finite number > 0 (s), got {self.max_time!r}")
        self.scenario.check(self.sim)
        view, site = self.observation.view, self.sim.shape
        if view[0] > max(site) or view[1] > max(site):
            raise ValueError(f"observation.view {view} cells must not be larger than the site {site} cells")


class GradingCore:
    """The MDP for B sites at once on one batched simulator: what ``GradingEnv`` (B = 1) and
    ``GradingVectorEnv`` share. Env i draws all its randomness from its own generator, and its soil does not
    depend on the others (``substeps.plan_leg``), so env i of a batch behaves as a single env with the same
    generator. ``scenario`` is one name or several (``scenarios.scenario_names``): env i always plays the
    (i mod n)-th, so one vector env can train on Init and Edge at once."""

    def __init__(self, scenario: str | tuple[str, ...], config: EnvConfig, num_envs: int, backend: str, arch: str,
                 storage: str):
        self.scenario_names = scenario_names(scenario)
        if not isinstance(config, EnvConfig):
            raise ValueError(f"config must be an EnvConfig, got {type(config).__name__}")
        self.config, self.num_envs = config, num_envs
        self.sim = SoilSim(config.sim, num_envs=num_envs, backend=backend, arch=arch, storage=storage)
        obs = config.observation
        low = np.stack([np.full(obs.shape[1:], -1.0), np.zeros(obs.shape[1:])]).astype(np.float32)
        self.observation_space = gym.spaces.Box(low=low, high=np.ones(obs.shape, np.float32), dtype=np.float32)
        self.action_space = gym.spaces.MultiDiscrete([obs.pixels, obs.pixels])
        self.rngs: list[np.random.Generator | None] = [None] * num_envs
        self.scenarios = [None] * num_envs
        self.pose = np.zeros((num_envs, 3))
        self.belief_error = np.zeros((num_envs, 3))
        """Where the agent believes it is, less where it is (x, y, yaw): the view is cropped, and the action's
        pixels placed, at the believed pose; the legs run from the true one (``PoseNoise``)."""
        self.actions = np.zeros(num_envs, np.int64)
        self.elapsed = np.zeros(num_envs)
        self.total_reward = np.zeros(num_envs)
        self.volume = np.zeros(num_envs)
        self.height = np.zeros(num_envs)
        self.trajectories: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self.to_grade = np.zeros(num_envs)
        """The soil to grade (m^3): the volume above the target at the start plus what the dumper dropped."""
        self.done = np.zeros(num_envs, bool)
        self.failed = np.zeros(num_envs, bool)

    def reset_envs(self, envs, rngs) -> None:
        """New episodes in ``envs`` (distinct indices), env envs[k] drawn from ``rngs[k]`` (kept as its
        generator), all in one batch (``scenarios.apply_scenarios``): each ends as it would reset alone."""
        envs = np.asarray(envs, np.int64)
        if not len(envs):
            return
        names = self.scenario_names
        scenarios = [make_scenario(names[i % len(names)], self.config.sim, self.config.scenario, rng)
                     for i, rng in zip(envs, rngs)]
        apply_scenarios(self.sim, scenarios, envs)
        for i, rng, sc in zip(envs, rngs, scenarios):
            self.rngs[i], self.scenarios[i] = rng, sc
            self.pose[i] = sc.pose
            self.trajectories[i] = [self.pose[i].copy()]
        self.actions[envs], self.elapsed[envs], self.total_reward[envs] = 0, 0.0, 0.0
        volume, height = self._metrics()
        self.volume[envs], self.height[envs] = volume[envs], height[envs]
        self.to_grade[envs] = volume[envs]
        self.done[envs] = self.failed[envs] = False

    def _metrics(self):
        """Volume and mean height left above the target (plus the grade tolerance), per env."""
        return self.sim.left_above(tolerance=self.config.reward.grade_tolerance)

    def believed_pose(self) -> np.ndarray:
        """The poses the agent believes in, kept inside the site (where the view can be cropped)."""
        width, height = self.config.sim.extent
        b = self.pose + self.belief_error
        return np.column_stack([np.clip(b[:, 0], 0, width), np.clip(b[:, 1], 0, height), b[:, 2]])

    def observe(self, envs=None) -> np.ndarray:
        """The observations of every env (B, ...), or of ``envs`` only (K, ...)."""
        pose = self.believed_pose()
        return self.sim.observe(pose if envs is None else pose[envs], self.config.observation, envs)

    def check_actions(self, actions) -> np.ndarray:
        a = np.asarray(actions)
        n = self.action_space.nvec[0]
        if a.shape != (self.num_envs, 2) or not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() >= n:
            raise ValueError(f"action must be two integer pixel indices in [0, {n}) per env, shape "
                             f"({self.num_envs}, 2) (or (2,) for a single env), got {actions!r}")
        return a.astype(np.int64)

    def step(self, actions, frozen=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """Run one action per env; returns rewards, terminated, truncated and the per-env infos.

        ``frozen`` (B,) bool marks envs that sit this step out (the vector env's ended ones: just reset in
        NEXT_STEP autoreset, frozen in DISABLED): their action is treated like a failed one, not run, but without
        the penalty, and nothing about them changes (no legs, no soil, no dumper, no counters, reward 0); their
        flags and info are the caller's to keep."""
        a = self.check_actions(actions)
        if frozen is None:
            frozen = np.zeros(self.num_envs, bool)
        else:
            frozen = np.asarray(frozen)
            if frozen.shape != (self.num_envs,) or frozen.dtype != bool:
                raise ValueError(f"frozen must be a bool array of shape ({self.num_envs},), got {frozen!r}")
        c = self.config
        points = pixel_centres(self.believed_pose(), a, c.observation, c.sim.cell_size)  # (B, 2, 2): p and s
        width, height = c.sim.extent
        failed = ((points[..., 0] < 0) | (points[..., 0] > width) | (points[..., 1] < 0)
                  | (points[..., 1] > height)).any(axis=1) & ~frozen
        # A failed action is not run: its env stays where it is. A frozen env does not even turn to the piles.
        idle = failed | frozen
        p = np.where(idle[:, None], self.pose[:, :2], points[:, 0])
        s = np.where(idle[:, None], self.pose[:, :2], points[:, 1])
        face = np.array([self.pose[i, 2] if frozen[i] else sc.pose[2] for i, sc in enumerate(self.scenarios)])
        legs = plan_action(self.pose, p, s, face)
        duration = np.zeros(self.num_envs)
        for leg in legs:
            duration += self.sim.drive(leg.start, leg.end, leg.blade_down).duration
            for i in np.flatnonzero(~idle):
                self.trajectories[i].append(leg.end[i].copy())
        duration[frozen] = 0.0
        self.pose = np.where(frozen[:, None], self.pose, legs[-1].end)
        self.actions += ~frozen
        self.elapsed += duration
        self._dump(~frozen)
        volume, mean_height = self._metrics()
        volume = np.where(frozen, self.volume, volume)
        mean_height = np.where(frozen, self.height, mean_height)
        # Done once the soil above the target is within tolerance and the dumper has no load left to drop.
        pending = np.array([bool(sc.dumps) and sc.dumps[-1].after_action > n for sc, n in zip(self.scenarios,
                                                                                            self.actions)])
        done = (volume <= c.reward.done_fraction * self.to_grade) & ~pending
        terminated = done | failed
        truncated = ~terminated & ((self.actions >= c.max_actions) | (self.elapsed >= c.max_time))
        # Truncated means not done: l_u, once, at the action that runs out of actions or time. A frozen env's
        # flags repeat its end, but its reward is 0, so its penalty is not paid again.
        reward = c.reward.step(self.volume, volume, self.height, mean_height, duration, done, failed, truncated)
        reward = np.where(frozen, 0.0, reward)
        self.volume, self.height = volume, mean_height
        self.total_reward += reward
        self.done, self.failed = np.where(frozen, self.done, done), np.where(frozen, self.failed, failed)
        infos = [self.info(i, legs if not idle[i] else []) for i in range(self.num_envs)]
        return reward, terminated, truncated, infos

    def _dump(self, running: np.ndarray) -> None:
        """The dumper's loads due after this action, in every env that ran one, landing together in one batch."""
        due = [(i, d) for i, sc in enumerate(self.scenarios) if running[i] for d in sc.dumps
               if d.after_action == self.actions[i]]
        if due:
            seeds = [int(self.rngs[i].integers(2**31)) for i, _ in due]
            for i, d in due:
                self.to_grade[i] += d.volume
            self.sim.drop([d.x for _, d in due], [d.y for _, d in due], [d.volume for _, d in due],
                          height=[d.height for _, d in due], radius=[d.radius for _, d in due],
                          envs=[i for i, _ in due], seed=seeds)

    def info(self, i: int, legs) -> dict:
        """Env i's metrics (the paper's four) and its last action's legs and trajectory. The trajectory is a list of
        (3,) poses, not an array: its length differs from env to env, and ``VectorEnv._add_info`` (what a
        ``SyncVectorEnv`` of ``GradingEnv``s batches infos with) stacks arrays of one shape only."""
        return {"volume": float(self.volume[i]), "height": float(self.height[i]), "time": float(self.elapsed[i]),
                "total_reward": float(self.total_reward[i]), "actions": int(self.actions[i]),
                "done": bool(self.done[i]), "failed": bool(self.failed[i]), "to_grade": float(self.to_grade[i]),
                "legs": [(leg.name, leg.start[i].copy(), leg.end[i].copy(), leg.blade_down) for leg in legs],
                "trajectory": list(np.array(self.trajectories[i]))}

    def peek_rewards(self, actions, frozen=None) -> np.ndarray:
        """The rewards (B,) that ``actions`` would get from the current state, which is left exactly as it was:
        the MDP step alone (no observation, no autoreset), its changes undone. The trajectories are cut back to
        their lengths rather than copied."""
        lengths = [len(t) for t in self.trajectories]
        state = self.save_state(trajectories=False)
        try:
            return self.step(actions, frozen)[0]
        finally:
            self.restore_state(state)
            for t, n in zip(self.trajectories, lengths):
                del t[n:]

    def save_state(self, trajectories: bool = True) -> dict:
        """A copy of everything the next steps depend on: soil, poses, counters, scenarios and generators (and the
        trajectories, unless told not to: ``restore_state`` then leaves them as they are)."""
        return {"soil": self.sim.get_state(), "pose": self.pose.copy(), "actions": self.actions.copy(),
                "elapsed": self.elapsed.copy(), "total_reward": self.total_reward.copy(),
                "volume": self.volume.copy(), "height": self.height.copy(), "to_grade": self.to_grade.copy(),
                "done": self.done.copy(), "failed": self.failed.copy(),
                "trajectories": [[p.copy() for p in t] for t in self.trajectories] if trajectories else None,
                "scenarios": list(self.scenarios), "rngs": [r.bit_generator.state if r else None for r in self.rngs]}

    def restore_state(self, state: dict) -> None:
        self.sim.set_state(state["soil"])
        for key in ("pose", "actions", "elapsed", "total_reward", "volume", "height", "to_grade", "done", "failed"):
            setattr(self, key, state[key].copy())
        if state["trajectories"] is not None:
            self.trajectories = [[p.copy() for p in t] for t in state["trajectories"]]
        self.scenarios = list(state["scenarios"])
        for r, saved in zip(self.rngs, state["rngs"]):
            if r is not None:
                r.bit_generator.state = saved


class GradingEnv(gym.Env):
    """One grading site; see the module docstring for the MDP."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, scenario: str = "random", config: EnvConfig | None = None, backend: str = "taichi",
                 arch: str = "auto", storage: str = "ndarray", render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.core = GradingCore(scenario, EnvConfig() if config is None else config, 1, backend, arch, storage)
        self.config, self.sim = self.core.config, self.core.sim
        self.observation_space, self.action_space = self.core.observation_space, self.core.action_space
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.core.reset_envs([0], [self.np_random])
        self._started = True
        return self.core.observe()[0], self.core.info(0, [])

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        reward, terminated, truncated, infos = self.core.step(np.asarray(action)[None])
        return self.core.observe()[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), infos[0]

    def save_state(self) -> dict:
        return self.core.save_state()

    def restore_state(self, state: dict) -> None:
        self.core.restore_state(state)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        core = self.core
        zone = core.scenarios[0].target > core.scenarios[0].base if core.scenarios[0] is not None else None
        return render_site(self.sim.heights()[0] - self.sim.target()[0], self.config.sim, core.pose[0],
                           np.array(core.trajectories[0]), zone)


def render_site(dh: np.ndarray, config: SimConfig, pose: np.ndarray, trajectory: np.ndarray,
                zone: np.ndarray | None, scale: int = 3) -> np.ndarray:
    """An RGB picture (uint8) of dH (blue below the target, white at it, brown above), the target zone's
    outline, the trajectory and the dozer (a triangle pointing along its heading); row 0 at the top is y max."""
    import cv2  # loads on first use: `import agpnet_taichi.env` goes without it

    level = np.clip(dh / max(float(np.abs(dh).max()), 1e-6), -1, 1)
    rgb = np.empty((*dh.shape, 3), np.float64)
    above, below = np.clip(level, 0, 1)[..., None], np.clip(-level, 0, 1)[..., None]
    rgb[:] = 1.0
    rgb = rgb * (1 - above) + np.array([0.55, 0.35, 0.15]) * above
    rgb = rgb * (1 - below) + np.array([0.15, 0.35, 0.8]) * below
    img = np.ascontiguousarray(np.flipud((rgb * 255).astype(np.uint8)))
    img = np.ascontiguousarray(np.repeat(np.repeat(img, scale, axis=0), scale, axis=1))
    rows = dh.shape[0]

    def px(xy):
        xy = np.atleast_2d(xy)
        return np.stack([xy[:, 0] / config.cell_size * scale, (rows - xy[:, 1] / config.cell_size) * scale],
                        axis=-1).round().astype(np.int32)

    if zone is not None:
        contours, _ = cv2.findContours(np.flipud(zone).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, [c * scale for c in contours], -1, (0, 150, 0), 1)
    if len(trajectory) > 1:
        cv2.polylines(img, [px(trajectory[:, :2])], False, (200, 0, 0), 1)
    m = config.machine
    f, left = np.array([math.cos(pose[2]), math.sin(pose[2])]), np.array([-math.sin(pose[2]), math.cos(pose[2])])
    tip = pose[:2] + m.blade_offset * f
    tail = pose[:2] - 0.5 * m.length * f
    triangle = np.stack([tip, tail + 0.5 * m.blade.width * left, tail - 0.5 * m.blade.width * left])
    cv2.fillPoly(img, [px(triangle)], (230, 180, 0))
    return img


_AUTORESET = gym.vector.AutoresetMode
_AUTORESET_NAMES = {m.name.lower(): m for m in _AUTORESET} | {m.value: m for m in _AUTORESET}


def _autoreset_mode(mode) -> gym.vector.AutoresetMode:
    if isinstance(mode, _AUTORESET):
        return mode
    if isinstance(mode, str) and mode in _AUTORESET_NAMES:
        return _AUTORESET_NAMES[mode]
    raise ValueError(f"autoreset_mode must be a gym.vector.AutoresetMode or one of {sorted(_AUTORESET_NAMES)}, "
                     f"got {mode!r}")


def _is_seed(value) -> bool:
    return value is None or is_int(value) and value >= 0


class GradingVectorEnv(gym.vector.VectorEnv):
    """B grading sites stepped together through the batched kernels: one simulator, one launch per stage.

    A drop-in for ``gym.vector.SyncVectorEnv`` of B ``GradingEnv``s with the same ``autoreset_mode``: the same
    observations, rewards, flags and infos (a dict of arrays, each key with its ``_key`` mask, built by
    ``VectorEnv._add_info``), only faster. Every step resets its envs in one batch and observes once.

    - NEXT_STEP (the default, as in Gymnasium): an env that ended is reset by the next ``step``, which ignores
      its action and returns the new episode's first observation and info, reward 0, both flags False.
    - SAME_STEP: an ended env is reset within the same ``step``; the ended episode's last observation and info
      are in ``infos["final_obs"]`` (an object array) and ``infos["final_info"]`` (masked by ``_final_obs`` and
      ``_final_info``), for bootstrapping (``policies.ppo``).
    - DISABLED: ``reset(options={"reset_mask": mask})`` starts new episodes in the masked envs only. Where
      ``SyncVectorEnv`` would fail, an ended env that is stepped again is frozen: its action is not run (no
      legs, no soil change, reward 0) and its flags, observation and info repeat as they were at the end
      (``rollout.run_episodes`` queues episodes through the slots this way).

    ``reset(seed=S)`` seeds env i with S + i, or takes a list of B seeds (None entries, and the unmasked ones
    with a mask, unused), so that env i behaves exactly as ``GradingEnv`` reset with that seed (and env i's
    scenario, the (i mod n)-th where ``scenario`` names several: a mixed batch); an unseeded
    reset keeps each env's generator (fresh entropy only on its first reset), as ``gym.Env.reset`` does.
    """

    metadata = {"autoreset_mode": _AUTORESET.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int, scenario: str | tuple[str, ...] = "random", config: EnvConfig | None = None,
                 backend: str = "taichi", arch: str = "auto", storage: str = "ndarray",
                 autoreset_mode: gym.vector.AutoresetMode | str = gym.vector.AutoresetMode.NEXT_STEP):
        if not (isinstance(num_envs, int) and 1 <= num_envs <= 4096):
            raise ValueError(f"num_envs must be an integer in [1, 4096], got {num_envs!r}")
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.core = GradingCore(scenario, EnvConfig() if config is None else config, num_envs, backend, arch,
                                storage)
        self.metadata = {**type(self).metadata, "autoreset_mode": self.autoreset_mode}
        self.num_envs = num_envs
        self.single_observation_space = self.core.observation_space
        self.single_action_space = self.core.action_space
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._started = False
        # The envs whose episode ended at the last step and that no reset has started again (SyncVectorEnv's
        # _autoreset_envs): NEXT_STEP resets them at the next step, DISABLED freezes them with their final info.
        self._terminated, self._truncated = np.zeros(num_envs, bool), np.zeros(num_envs, bool)
        self._final_infos: list[dict | None] = [None] * num_envs

    @property
    def _ended(self) -> np.ndarray:
        return self._terminated | self._truncated

    def _check_reset(self, seed, options) -> tuple[np.ndarray, list]:
        """The reset's mask and per-env seeds, or a ValueError before anything changes."""
        b = self.num_envs
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"options must be None or a dict, got {options!r}")
        mask = np.ones(b, bool)
        if options is not None and options.get("reset_mask") is not None:
            mask = options["reset_mask"]
            if not (isinstance(mask, np.ndarray) and mask.shape == (b,) and mask.dtype == bool and mask.any()):
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({b},) with at least one "
                                 f"True, got {options['reset_mask']!r}")
            if not self._started and not mask.all():
                raise ValueError("options['reset_mask'] must select every env on the first reset")
        if _is_seed(seed) and seed is not None:
            seeds = [int(seed) + i for i in range(b)]
        elif seed is None:
            seeds = [None] * b
        elif isinstance(seed, (list, tuple)) and len(seed) == b and all(map(_is_seed, seed)):
            seeds = [None if s is None else int(s) for s in seed]
        else:
            raise ValueError(f"seed must be None, an integer >= 0 or a list of {b} such integers or None, "
                             f"got {seed!r}")
        return mask, seeds

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        mask, seeds = self._check_reset(seed, options)
        envs = np.flatnonzero(mask)
        rngs = self.core.rngs
        self.core.reset_envs(envs, [rngs[i] if seeds[i] is None and rngs[i] is not None
                                    else gym.utils.seeding.np_random(seeds[i])[0] for i in envs])
        self._terminated[envs] = self._truncated[envs] = False
        for i in envs:
            self._final_infos[i] = None
        self._started = True
        return self.core.observe(), self._batch_infos((i, self.core.info(i, [])) for i in envs)

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        actions = self.core.check_actions(actions)  # before the NEXT_STEP resets change anything
        mode, ended = self.autoreset_mode, self._ended
        if mode == _AUTORESET.NEXT_STEP and ended.any():
            self._autoreset(np.flatnonzero(ended))
        # The ended envs (reset now in NEXT_STEP, frozen in DISABLED, none in SAME_STEP) sit this step out.
        reward, terminated, truncated, infos = self.core.step(actions, frozen=ended)
        if mode == _AUTORESET.DISABLED:
            terminated = np.where(ended, self._terminated, terminated)
            truncated = np.where(ended, self._truncated, truncated)
            for i in range(self.num_envs):
                if ended[i]:
                    infos[i] = self._final_infos[i]
                elif terminated[i] or truncated[i]:
                    self._final_infos[i] = infos[i]
        else:
            terminated &= ~ended
            truncated &= ~ended
        obs = self.core.observe()
        finals = {}
        if mode != _AUTORESET.SAME_STEP:
            self._terminated, self._truncated = terminated.copy(), truncated.copy()
        elif (terminated | truncated).any():
            done = np.flatnonzero(terminated | truncated)
            finals = {i: {"final_obs": obs[i].copy(), "final_info": infos[i]} for i in done}
            self._autoreset(done)
            obs[done] = self.core.observe(done)  # the others' observations stand
            for i in done:
                infos[i] = self.core.info(i, [])
        items = []
        for i, info in enumerate(infos):  # in SyncVectorEnv's order: an env's final obs and info, then its info
            items += [(i, finals[i]), (i, info)] if i in finals else [(i, info)]
        return obs, reward.astype(np.float64), terminated, truncated, self._batch_infos(items)

    def _autoreset(self, envs: np.ndarray) -> None:
        """New episodes in ``envs``, in one batch, each from its own generator (an unseeded ``reset``)."""
        self.core.reset_envs(envs, [self.core.rngs[i] for i in envs])

    def _batch_infos(self, items) -> dict:
        """(env, info) pairs, in order, as Gymnasium's vector info: a dict of arrays with ``_key`` masks."""
        out = {}
        for i, info in items:
            out = self._add_info(out, info, i)
        return out

    def peek_rewards(self, actions) -> np.ndarray:
        """The rewards (B,) float64 that ``actions`` would get now, the state left exactly as it was: what ``step``
        would return as rewards (0 for an env that ended at the last step in NEXT_STEP or DISABLED mode: it
        sits the step out), without its observation or autoreset."""
        if not self._started:
            raise RuntimeError("call reset() before peeking at rewards")
        return self.core.peek_rewards(actions, self._ended).astype(np.float64)

    def save_state(self) -> dict:
        """The core's state plus the envs that ended at the last step (to reset next, or frozen), with their
        flags and final infos."""
        return {**self.core.save_state(), "autoreset": (self._terminated.copy(), self._truncated.copy(),
                                                        list(self._final_infos))}

    def restore_state(self, state: dict) -> None:
        """Also takes a state without the vector env's part (a core's, or a checkpoint's from before it): then no
        env has ended."""
        self.core.restore_state(state)
        b = self.num_envs
        terminated, truncated, final_infos = state.get("autoreset", (np.zeros(b, bool), np.zeros(b, bool), [None] * b))
        self._terminated, self._truncated, self._final_infos = terminated.copy(), truncated.copy(), list(final_infos)
