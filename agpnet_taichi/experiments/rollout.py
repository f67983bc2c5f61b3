"""Episodes: what a policy did in the environment, kept for the evaluation table, the figures and the dataset.

``run_episodes`` runs a policy for a number of seeded episodes on one ``GradingVectorEnv`` in DISABLED autoreset
mode: its B slots take episodes from a queue (episode k is reset with seed + k), a slot whose episode ended is
reset with the next episode's seed, and a slot with nothing left to run stays frozen until all are done. Env i
of a batch behaves as a single env with the same seed, so the episodes of a deterministic policy do not depend
on B. Under ``noise`` (an ``uncertainty.NoiseConfig``) the vector env is wrapped by ``NoiseConfig.wrap_vector``:
the policy acts on, and the episode records, the noisy observations, while the legs run from the true pose;
episode k's noise is drawn from generators seeded by its reset seed, so it does not depend on B either. A
policy that draws (``episode_rngs``: the random policy, a sampled network) gets one generator per episode,
seeded by its reset seed (``episode_rng``), so its episodes do not depend on B or on the order they ran in; a
network policy's logits do not depend on the batch (``NetworkPolicy`` runs its net row by row). So an episode's
result depends on its seed alone, which lets ``distributed`` run the episodes in shards.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np

from ..checks import is_int
from ..env import EnvConfig, GradingVectorEnv
from ..env.episode import Episode
from ..env.scenarios import SCENARIOS
from ..env.uncertainty import noise_of
from ..policies import NAMES, is_checkpoint_path, make_policy
from ..progress import ProgressBar


POLICY_STREAM = 0x706F6C
"""Mixed into an episode's reset seed for its policy's generator, so that the policy's draws are not the env's."""


def episode_rng(seed: int) -> np.random.Generator:
    """The generator of the policy's draws in the episode reset with ``seed`` (``episode_rngs``)."""
    return np.random.default_rng([int(seed), POLICY_STREAM])


MAX_DEFAULT_ENVS = 16
"""Slots of the vector env when ``num_envs`` is not given (fewer when there are fewer episodes)."""


def recorded_episodes(record_maps, episodes: int) -> set[int]:
    """The episode indices whose maps are kept, from False, True or a collection of indices."""
    if record_maps is False or record_maps is None:
        return set()
    if record_maps is True:
        return set(range(episodes))
    if isinstance(record_maps, (str, bytes)) or not isinstance(record_maps, Collection) \
            or not all(is_int(k) and 0 <= k < episodes for k in record_maps):
        raise ValueError(f"record_maps must be False, True or a collection of episode indices in [0, {episodes}), "
                         f"got {record_maps!r}")
    return {int(k) for k in record_maps}


class _Recorder:
    """What one slot gathers of the episode it runs."""

    def __init__(self, k: int, seed: int, pose: np.ndarray, info: dict, i: int, dh, zone):
        self.k, self.seed = k, seed
        self.rng = episode_rng(seed)
        self.observations: list[np.ndarray] = []
        self.true_observations: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.poses = [pose.copy()]
        self.volume_first, self.height_first = float(info["volume"][i]), float(info["height"][i])
        self.maps = None if dh is None else [dh]
        self.zone = zone


def run_episodes(policy, scenario: str, episodes: int, seed: int = 0, config=None, backend: str = "taichi",
                 storage: str = "ndarray", arch: str = "auto", num_envs: int | None = None, record_maps=False,
                 progress: bool = False, noise=None, record_true: bool = False, sample: bool = False) -> list[Episode]:
    """Run ``episodes`` episodes of ``policy`` (an object with ``act``, or a name for
    ``policies.make_policy(name, config, seed, sample)``) on ``scenario``; episode k is reset with ``seed + k``. Returns
    them ordered by k. ``num_envs`` slots (default min(episodes, 16); never more than ``episodes``) run on one
    vector env. ``record_maps`` (False, True, or a collection of episode indices) says whose dH maps and target
    zone are kept. ``progress`` shows a rich progress bar of finished episodes on stderr. ``noise``: a
    ``uncertainty.NoiseConfig`` (None: none) the episodes run under; ``record_true`` also keeps, step by step,
    the observation without the noise (``Episode.true_observations``)."""
    config = EnvConfig() if config is None else config
    if not isinstance(config, EnvConfig):
        raise ValueError(f"config must be an EnvConfig or None, got {type(config).__name__}")
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario must be one of {SCENARIOS}, got {scenario!r}")
    if not (is_int(episodes) and episodes >= 1):
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if not (is_int(seed) and seed >= 0):
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if num_envs is not None and not (is_int(num_envs) and 1 <= num_envs <= 4096):
        raise ValueError(f"num_envs must be None or an integer in [1, 4096], got {num_envs!r}")
    if (policy not in NAMES and not is_checkpoint_path(policy)) if isinstance(policy, str) \
            else not callable(getattr(policy, "act", None)):
        raise ValueError(f"policy must be one of {NAMES}, the path of a checkpoint file or an object with "
                         f"act(obs), got {policy!r}")
    recorded = recorded_episodes(record_maps, episodes)
    noise = noise_of(noise)
    if not isinstance(record_true, bool):
        raise ValueError(f"record_true must be True or False, got {record_true!r}")
    if isinstance(policy, str):
        policy = make_policy(policy, config, seed, sample)
    name = str(getattr(policy, "name", type(policy).__name__))
    draws = bool(getattr(policy, "episode_rngs", False))
    seed, episodes = int(seed), int(episodes)

    b = min(episodes, MAX_DEFAULT_ENVS if num_envs is None else int(num_envs))
    venv = noise.wrap_vector(GradingVectorEnv(b, scenario, config, backend=backend, arch=arch, storage=storage,
                                              autoreset_mode="disabled"))
    core = venv.unwrapped.core  # poses, soil and scenarios: the true ones, whatever the noise
    slots: list[_Recorder | None] = [None] * b
    results: list[Episode | None] = [None] * episodes

    def dh_maps() -> np.ndarray:
        return (core.sim.heights() - core.sim.target()).astype(np.float32)

    def start(slot_ids, first_k: dict[int, int], info) -> None:
        """Slot i begins episode first_k[i], just reset."""
        dh = dh_maps() if any(first_k[i] in recorded for i in slot_ids) else None
        for i in slot_ids:
            k = first_k[i]
            keep = k in recorded
            sc = core.scenarios[i]
            slots[i] = _Recorder(k, seed + k, core.pose[i], info, i, dh[i].copy() if keep else None,
                                 np.asarray(sc.target > sc.base) if keep else None)

    obs, info = venv.reset(seed=[seed + k for k in range(b)])
    start(range(b), {i: i for i in range(b)}, info)
    queued = b

    with ProgressBar(progress, f"{name} / {scenario}", episodes) as advance:
        while any(r is not None for r in slots):
            active = np.array([r is not None for r in slots])
            ids = np.flatnonzero(active)
            chosen = np.asarray(policy.act(obs[ids], rngs=[slots[i].rng for i in ids]) if draws
                                else policy.act(obs[ids]))
            if chosen.shape != (len(ids), 2) or not np.issubdtype(chosen.dtype, np.integer):
                raise ValueError(f"policy.act must return integer actions of shape ({len(ids)}, 2), got "
                                 f"{chosen.dtype} {chosen.shape}")
            actions = np.zeros((b, 2), np.int64)
            actions[ids] = chosen
            # the view at the true pose, without depth noise (the same as obs without noise)
            true = (core.sim.observe(core.pose[ids], config.observation, ids) if noise.active else obs[ids]) \
                if record_true else None
            for n, i in enumerate(ids):
                slots[i].observations.append(obs[i].copy())
                slots[i].actions.append(actions[i].copy())
                if true is not None:
                    slots[i].true_observations.append(true[n].copy())
            obs, reward, terminated, truncated, info = venv.step(actions)
            dh = dh_maps() if any(slots[i].maps is not None for i in ids) else None
            ended = []
            for i in ids:
                r = slots[i]
                r.rewards.append(float(reward[i]))
                r.poses.append(core.pose[i].copy())
                if r.maps is not None:
                    r.maps.append(dh[i].copy())
                if terminated[i] or truncated[i]:
                    results[r.k] = _finish(r, name, scenario, config, bool(terminated[i]), bool(truncated[i]),
                                           info, i)
                    slots[i] = None
                    ended.append(i)
                    advance()
            refill = ended[: max(0, episodes - queued)]
            if refill:
                mask = np.zeros(b, bool)
                mask[refill] = True
                ks = {i: queued + n for n, i in enumerate(refill)}
                queued += len(refill)
                seeds = [seed + ks[i] if i in ks else None for i in range(b)]
                obs, info = venv.reset(seed=seeds, options={"reset_mask": mask})
                start(refill, ks, info)
    return results


def _finish(r: _Recorder, policy: str, scenario: str, config, terminated: bool, truncated: bool, info: dict,
            i: int) -> Episode:
    volume = float(info["volume"][i])
    done = bool(info["done"][i])
    return Episode(
        policy=policy, scenario=scenario, seed=r.seed,
        observations=np.array(r.observations, np.float32),
        actions=np.array(r.actions, np.int64).reshape(-1, 2),
        rewards=np.array(r.rewards, np.float64),
        poses=np.array(r.poses, np.float64),
        trajectory=np.array(info["trajectory"][i], np.float64),
        volume=volume, height=float(info["height"][i]), time=float(info["time"][i]),
        total_reward=float(info["total_reward"][i]),
        done=done, failed=terminated and not done, truncated=truncated,
        volume_first=r.volume_first, height_first=r.height_first, to_grade=float(info["to_grade"][i]),
        maps=None if r.maps is None else np.array(r.maps, np.float32),
        target_zone=r.zone,
        true_observations=np.array(r.true_observations, np.float32) if r.true_observations else None)
