"""The expert dataset: state-action pairs of whole episodes, for behaviour cloning (the paper clones 150 SnP
episodes).

One file per dataset, a compressed ``.npz`` (``np.savez_compressed``) that numpy alone can read, written
atomically. The step table holds one row per action taken (N rows in all); the episode table one row per
episode (E rows); a ``meta`` entry holds UTF-8 JSON: the format name and version, the policy, the scenario
names, the full ``EnvConfig`` the episodes ran under, and a SHA-256 digest of every array. The format is
described field by field in ``docs/dataset.md``.

``load_dataset`` checks everything it can before handing the arrays out (format, version, digests, shapes,
dtypes, the step table against the episode table, and optionally the config), so that a learner never trains on
a truncated, corrupted or mismatched file without being told. ``collect`` collects one (the expert's episodes,
or DAgger's relabelled ones).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..checks import is_number
from ..io import atomic_write, config_difference, config_dict, config_from_dict, jsonable, read_npz
from .episode import Episode
from .grading import EnvConfig
from .uncertainty import NoiseConfig

FORMAT = "agpnet-dataset"
FORMAT_VERSION = 1
"""Bumped on any change to the arrays' names, dtypes, shapes or meaning; readers refuse versions they do not
know."""

STEP_ARRAYS = {"observations": np.float32, "actions": np.int64, "rewards": np.float64, "episode": np.int64,
               "step": np.int64}
"""The step table: one row per action (N rows)."""
EPISODE_ARRAYS = {"episode_seed": np.int64, "episode_scenario": np.int64, "episode_length": np.int64,
                  "episode_volume": np.float64, "episode_height": np.float64, "episode_time": np.float64,
                  "episode_reward": np.float64, "episode_done": np.bool_, "episode_failed": np.bool_,
                  "episode_truncated": np.bool_, "episode_volume_first": np.float64,
                  "episode_height_first": np.float64}
"""The episode table: one row per episode (E rows)."""
ARRAYS = {**STEP_ARRAYS, **EPISODE_ARRAYS}
META_KEY = "meta"


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


# --------------------------------------------------------------------------------------------------------------
# Writing


def _episode_arrays(episodes: Sequence[Episode], config: EnvConfig) -> tuple[dict[str, np.ndarray], str, list[str]]:
    """The arrays of the file, the policy name and the scenario list; every check before any is built."""
    if isinstance(episodes, Episode) or not isinstance(episodes, Sequence):
        raise ValueError(f"episodes must be a list of Episode, got {type(episodes).__name__}")
    if len(episodes) == 0:
        raise ValueError("episodes must hold at least one Episode, got an empty list")
    obs_shape, pixels = config.observation.shape, config.observation.pixels
    policies, scenarios = [], []
    for k, ep in enumerate(episodes):
        where = f"episodes[{k}]"
        if not isinstance(ep, Episode):
            raise ValueError(f"{where} must be an Episode, got {type(ep).__name__}")
        if not (isinstance(ep.policy, str) and ep.policy):
            raise ValueError(f"{where}.policy must be a non-empty string, got {ep.policy!r}")
        if not (isinstance(ep.scenario, str) and ep.scenario):
            raise ValueError(f"{where}.scenario must be a non-empty string, got {ep.scenario!r}")
        if not (isinstance(ep.seed, (int, np.integer)) and not isinstance(ep.seed, bool)
                and -2**63 <= int(ep.seed) < 2**63):
            raise ValueError(f"{where}.seed must be an integer in [-2^63, 2^63), got {ep.seed!r}")
        obs, actions, rewards = (np.asarray(x) for x in (ep.observations, ep.actions, ep.rewards))
        t = len(actions) if actions.ndim else -1
        if t < 1:
            raise ValueError(f"{where}.actions must hold at least one action, shape (T >= 1, 2), "
                             f"got shape {actions.shape}")
        if obs.shape != (t, *obs_shape):
            raise ValueError(f"{where}.observations must have shape (T, *config.observation.shape) = "
                             f"{(t, *obs_shape)}, got {obs.shape}")
        if obs.dtype != np.float32:
            raise ValueError(f"{where}.observations must be float32, got {obs.dtype}")
        if actions.shape != (t, 2) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"{where}.actions must be integers of shape (T, 2), got {actions.dtype} "
                             f"{actions.shape}")
        if actions.min() < 0 or actions.max() >= pixels:
            raise ValueError(f"{where}.actions must be pixel indices in [0, {pixels}), got values in "
                             f"[{actions.min()}, {actions.max()}]")
        if rewards.shape != (t,) or not np.issubdtype(rewards.dtype, np.floating):
            raise ValueError(f"{where}.rewards must be floats of shape (T,) = ({t},), got {rewards.dtype} "
                             f"{rewards.shape}")
        for name in ("volume", "height", "time", "total_reward", "volume_first", "height_first"):
            value = getattr(ep, name)
            if not is_number(value):
                raise ValueError(f"{where}.{name} must be a finite number, got {value!r}")
        for name in ("done", "failed", "truncated"):
            if not isinstance(getattr(ep, name), (bool, np.bool_)):
                raise ValueError(f"{where}.{name} must be a bool, got {getattr(ep, name)!r}")
        policies.append(ep.policy)
        if ep.scenario not in scenarios:
            scenarios.append(ep.scenario)
    if len(set(policies)) != 1:
        raise ValueError(f"episodes must all come from one policy, got {sorted(set(policies))}")
    lengths = np.array([len(ep.actions) for ep in episodes], np.int64)
    arrays = {
        "observations": np.concatenate([np.asarray(ep.observations) for ep in episodes]).astype(np.float32),
        "actions": np.concatenate([np.asarray(ep.actions) for ep in episodes]).astype(np.int64),
        "rewards": np.concatenate([np.asarray(ep.rewards) for ep in episodes]).astype(np.float64),
        "episode": np.repeat(np.arange(len(episodes), dtype=np.int64), lengths),
        "step": np.concatenate([np.arange(t, dtype=np.int64) for t in lengths]),
        "episode_seed": np.array([int(ep.seed) for ep in episodes], np.int64),
        "episode_scenario": np.array([scenarios.index(ep.scenario) for ep in episodes], np.int64),
        "episode_length": lengths,
    }
    for name, attr in (("volume", "volume"), ("height", "height"), ("time", "time"), ("reward", "total_reward"),
                       ("volume_first", "volume_first"), ("height_first", "height_first")):
        arrays[f"episode_{name}"] = np.array([float(getattr(ep, attr)) for ep in episodes], np.float64)
    for name in ("done", "failed", "truncated"):
        arrays[f"episode_{name}"] = np.array([bool(getattr(ep, name)) for ep in episodes], np.bool_)
    return arrays, policies[0], scenarios


def write_dataset(path, episodes: list[Episode], config: EnvConfig, meta: dict | None = None) -> Path:
    """Write ``episodes`` (all from one policy, run under ``config``) to ``path`` as one compressed ``.npz``,
    atomically: the file appears whole or not at all, and an existing file is only replaced by a complete one.
    ``meta`` (JSON-serializable) is stored under ``meta["user"]``. Returns the path (no suffix is added)."""
    if not isinstance(path, (str, os.PathLike)) or Path(path).is_dir():
        raise ValueError(f"path must be a file path (str or os.PathLike, not a folder), got {path!r}")
    if not isinstance(config, EnvConfig):
        raise ValueError(f"config must be an EnvConfig, got {type(config).__name__}")
    cfg = config_dict(config)
    if meta is not None and not isinstance(meta, dict):
        raise ValueError(f"meta must be a dict (JSON-serializable) or None, got {type(meta).__name__}")
    user = jsonable(meta if meta is not None else {}, "meta")
    arrays, policy, scenarios = _episode_arrays(episodes, config)
    n, e = len(arrays["actions"]), len(arrays["episode_seed"])
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "policy": policy,
        "scenarios": scenarios,
        "config": cfg,
        "agpnet_version": __version__,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "counts": {"steps": n, "episodes": e, "done": int(arrays["episode_done"].sum()),
                   "failed": int(arrays["episode_failed"].sum()),
                   "truncated": int(arrays["episode_truncated"].sum()),
                   "per_scenario": {s: int((arrays["episode_scenario"] == i).sum()) for i, s in enumerate(scenarios)}},
        "sha256": {name: _digest(a) for name, a in arrays.items()},
        "user": user,
    }
    blob = np.frombuffer(json.dumps(header, allow_nan=False).encode("utf-8"), np.uint8)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a bare name
            np.savez_compressed(f, **arrays, **{META_KEY: blob})

    return atomic_write(path, write)


# --------------------------------------------------------------------------------------------------------------
# Reading


@dataclass
class Dataset:
    """A loaded, validated dataset. Step arrays have N rows (one per action), episode arrays E rows; row i of
    the step table belongs to episode ``episode[i]`` and is its action number ``step[i]``."""

    path: Path
    observations: np.ndarray
    """(N, C, rows, cols) float32: the observation each action was chosen from."""
    actions: np.ndarray
    """(N, 2) int64: the actions (p, s), pixel indices of the view."""
    rewards: np.ndarray
    """(N,) float64."""
    episode: np.ndarray
    """(N,) int64: the row of the episode table."""
    step: np.ndarray
    """(N,) int64: 0 .. T - 1 within the episode."""
    episode_seed: np.ndarray
    episode_scenario: np.ndarray
    """(E,) int64: index into ``scenarios``."""
    episode_length: np.ndarray
    episode_volume: np.ndarray
    episode_height: np.ndarray
    episode_time: np.ndarray
    episode_reward: np.ndarray
    episode_done: np.ndarray
    episode_failed: np.ndarray
    episode_truncated: np.ndarray
    episode_volume_first: np.ndarray
    episode_height_first: np.ndarray
    meta: dict = field(repr=False)
    """The whole JSON header (format, policy, scenarios, config, digests, counts, ``user``)."""
    config_dict: dict = field(repr=False)
    """The ``EnvConfig`` the episodes ran under, in ``config_dict`` form."""

    def __len__(self) -> int:
        return len(self.actions)

    def episodes(self) -> int:
        """How many episodes (E)."""
        return len(self.episode_seed)

    @property
    def policy(self) -> str:
        return self.meta["policy"]

    @property
    def scenarios(self) -> list[str]:
        return list(self.meta["scenarios"])

    @property
    def user_meta(self) -> dict:
        return self.meta["user"]

    def episode_rows(self, k: int) -> slice:
        """The rows of the step table that belong to episode ``k`` (they are contiguous, in order)."""
        e = self.episodes()
        if not (isinstance(k, (int, np.integer)) and 0 <= k < e):
            raise ValueError(f"k must be an episode index in [0, {e}), got {k!r}")
        start = int(self.episode_length[:k].sum())
        return slice(start, start + int(self.episode_length[k]))

    def env_config(self) -> EnvConfig:
        """The stored config as an ``EnvConfig`` (to evaluate a learner on the same MDP)."""
        cfg = config_from_dict(EnvConfig, self.config_dict, "config")
        diff = config_difference(self.config_dict, config_dict(cfg))
        if diff:
            raise ValueError(f"{self.path}: the stored config does not rebuild exactly ({diff})")
        return cfg


def load_dataset(path, config: EnvConfig | None = None) -> Dataset:
    """Read and validate the dataset at ``path``; with ``config``, also refuse a file whose episodes ran under
    another config (naming the first field that differs). Every problem is a ValueError naming the file."""
    path = Path(path)
    if config is not None and not isinstance(config, EnvConfig):
        raise ValueError(f"config must be an EnvConfig or None, got {type(config).__name__}")
    if not path.is_file():
        raise ValueError(f"{path}: no such dataset file")

    def bad(what: str) -> ValueError:
        return ValueError(f"{path}: {what}")

    arrays, meta = read_npz(path, FORMAT, FORMAT_VERSION, ARRAYS, bad, kind="dataset", meta_key=META_KEY)
    for key, kind in (("policy", str), ("scenarios", list), ("config", dict), ("sha256", dict), ("counts", dict),
                      ("user", dict)):
        if not isinstance(meta.get(key), kind):
            raise bad(f"meta[{key!r}] must be a {kind.__name__}, got {type(meta.get(key)).__name__}")

    digests = meta["sha256"]
    for name, a in arrays.items():
        if digests.get(name) != _digest(a):
            raise bad(f"array {name!r} does not match its SHA-256 digest: the file is corrupted")
    for name, dtype in ARRAYS.items():
        if arrays[name].dtype != dtype:
            raise bad(f"array {name!r} must be {np.dtype(dtype)}, got {arrays[name].dtype}")
    _check_tables(arrays, meta, bad)

    if config is not None:
        diff = config_difference(meta["config"], config_dict(config))
        if diff:
            raise bad(f"the episodes ran under another config: {diff}")
    return Dataset(path=path, **arrays, meta=meta, config_dict=meta["config"])


def _check_tables(a: dict[str, np.ndarray], meta: dict, bad) -> None:
    """Shapes and the step table against the episode table."""
    n, e = len(a["actions"]), len(a["episode_seed"])
    obs = meta["config"].get("observation", {})
    try:
        view, n_log2 = tuple(obs["view"]), int(obs["downsample_log2"])
        obs_shape = (2, view[0] >> n_log2, view[1] >> n_log2)
    except (KeyError, TypeError, ValueError, IndexError) as err:
        raise bad(f"meta config.observation lacks a valid view and downsample_log2 ({err!r})") from err
    if n < 1 or e < 1:
        raise bad(f"the dataset must hold at least one step and one episode, got {n} steps, {e} episodes")
    if a["observations"].shape != (n, *obs_shape):
        raise bad(f"observations must have shape (N, *observation shape) = {(n, *obs_shape)}, got "
                  f"{a['observations'].shape}")
    if a["actions"].shape != (n, 2):
        raise bad(f"actions must have shape (N, 2) = ({n}, 2), got {a['actions'].shape}")
    for name in STEP_ARRAYS:
        if name not in ("observations", "actions") and a[name].shape != (n,):
            raise bad(f"{name} must have shape (N,) = ({n},), got {a[name].shape}")
    for name in EPISODE_ARRAYS:
        if a[name].shape != (e,):
            raise bad(f"{name} must have shape (E,) = ({e},), got {a[name].shape}")
    lengths = a["episode_length"]
    if lengths.min() < 1 or lengths.sum() != n:
        raise bad(f"episode_length must be >= 1 and sum to N = {n}, got sum {lengths.sum()}, min {lengths.min()}")
    if not (np.array_equal(a["episode"], np.repeat(np.arange(e), lengths))
            and np.array_equal(a["step"], np.concatenate([np.arange(t) for t in lengths]))):
        raise bad("episode and step must number the rows episode by episode (0 .. E-1, and 0 .. T-1 within each)")
    scenarios = meta["scenarios"]
    if a["episode_scenario"].min() < 0 or a["episode_scenario"].max() >= len(scenarios):
        raise bad(f"episode_scenario must index the {len(scenarios)} scenarios {scenarios}")
    pixels = obs_shape[1] * obs_shape[2]
    if a["actions"].min() < 0 or a["actions"].max() >= pixels:
        raise bad(f"actions must be pixel indices in [0, {pixels})")
    counts = meta["counts"]
    if counts.get("steps") != n or counts.get("episodes") != e:
        raise bad(f"meta counts ({counts.get('steps')} steps, {counts.get('episodes')} episodes) do not match "
                  f"the arrays ({n}, {e})")


# --------------------------------------------------------------------------------------------------------------
# Collecting


def dataset_noise(data: Dataset):
    """The ``uncertainty.NoiseConfig`` the dataset's episodes ran under (``collect_dataset``'s ``noise``); a file
    without it was collected without noise (written before the setting existed, or not by ``collect_dataset``)."""
    collect = data.user_meta.get("collect") if isinstance(data.user_meta, dict) else None
    return NoiseConfig.from_dict(collect.get("noise") if isinstance(collect, dict) else None)


def concat_datasets(datasets: Sequence[Dataset]) -> Dataset:
    """One dataset holding the episodes of ``datasets`` in order (DAgger's aggregate), in memory: the episode
    rows are renumbered, the scenario names merged, and ``policy`` is the policies joined by ``"+"``. All must
    have run under the same config (the first field that differs is named)."""
    if isinstance(datasets, Dataset) or not isinstance(datasets, Sequence) or not datasets \
            or not all(isinstance(d, Dataset) for d in datasets):
        raise ValueError("datasets must be a non-empty list of Dataset (load_dataset)")
    first = datasets[0]
    if len(datasets) == 1:
        return first
    for d in datasets[1:]:
        diff = config_difference(d.config_dict, first.config_dict)
        if diff:
            raise ValueError(f"{d.path}: the episodes ran under another config than {first.path}'s: {diff}")
    scenarios: list[str] = []
    for d in datasets:
        scenarios += [s for s in d.scenarios if s not in scenarios]
    arrays = {name: np.concatenate([getattr(d, name) for d in datasets]) for name in ARRAYS}
    arrays["episode"] = np.repeat(np.arange(sum(d.episodes() for d in datasets)), arrays["episode_length"])
    arrays["episode_scenario"] = np.concatenate([np.array([scenarios.index(d.scenarios[i]) for i in
                                                           d.episode_scenario], np.int64) for d in datasets])
    policy = "+".join(dict.fromkeys(d.policy for d in datasets))
    meta = {**first.meta, "policy": policy, "scenarios": scenarios, "sources": [str(d.path) for d in datasets],
            "counts": {"steps": len(arrays["actions"]), "episodes": len(arrays["episode_seed"])}}
    return Dataset(path=first.path, **arrays, meta=meta, config_dict=first.config_dict)


__all__ = ["ARRAYS", "FORMAT", "FORMAT_VERSION", "Dataset", "concat_datasets", "dataset_noise", "load_dataset",
           "write_dataset"]
