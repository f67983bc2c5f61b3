"""Collecting an expert dataset: a policy's episodes on the paper's scenarios, written with ``dataset``'s format,
their actions relabelled by an expert where asked (DAgger's aggregation step)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..env import EnvConfig
from ..env.dataset import write_dataset
from ..env.episode import Episode
from ..env.scenarios import SCENARIOS
from ..env.uncertainty import noise_of
from ..policies import make_policy
from .rollout import run_episodes


def relabel(episodes: Sequence[Episode], labeller, name: str) -> list[Episode]:
    """The episodes with their actions replaced by what ``labeller`` (an object with ``act``: the expert)
    chooses from the same states, and ``policy`` set to ``name``: DAgger's aggregation step (Ross, Gordon and
    Bagnell 2011), which labels the states a learner visits with the expert's actions. The expert sees an
    episode's ``true_observations`` where it has them (a privileged expert, for episodes run under noise: it
    labels from the true state what the learner saw through the noise), else its observations. Rewards, the
    (possibly noisy) observations kept and the episode table stay the acting policy's."""
    out = []
    for ep in episodes:
        seen = ep.observations if ep.true_observations is None else ep.true_observations
        actions = np.asarray(labeller.act(np.asarray(seen)), np.int64)
        if actions.shape != np.asarray(ep.actions).shape:
            raise ValueError(f"the labeller's act must return one (p, s) per observation, shape "
                             f"{np.asarray(ep.actions).shape}, got {actions.shape}")
        out.append(dataclasses.replace(ep, actions=actions, policy=name))
    return out


def collect_dataset(policy, scenarios, episodes: int, seed: int = 0, config: EnvConfig | None = None,
                    backend: str = "taichi", storage: str = "ndarray", arch: str = "auto",
                    num_envs: int | None = None, *, out, progress: bool = False, label=None, noise=None) -> Path:
    """Run ``policy`` for ``episodes`` episodes on each of ``scenarios`` (a name or a list of names) and write
    them to ``out``. Scenario i (in the order given) uses seeds ``seed + 1000 i + k``, k = 0 .. episodes - 1, so
    adding a scenario or more episodes (up to 1000) keeps the others' episodes as they were.

    ``label`` (a policy name or checkpoint path for ``policies.make_policy``, or None): record that policy's
    actions on the states ``policy`` visits instead of ``policy``'s own (``relabel``; DAgger with ``policy`` a
    learner and ``label`` the expert). The file's policy is then ``"POLICY>LABEL"``.

    ``noise`` (an ``uncertainty.NoiseConfig``, None: none): the episodes run under it, and the file holds the
    observations the policy saw, noise included; it is recorded in ``meta["user"]["collect"]["noise"]``
    (``dataset_noise``). A labeller labels from the true state (``relabel``: the observation without the noise),
    so that the learner is taught what the expert does where it stands, not what it would do misled by the
    noise (without noise the two are the same); ``meta["user"]["collect"]["label_view"]`` is then "true"."""
    names = [scenarios] if isinstance(scenarios, str) else list(scenarios) if isinstance(scenarios, Sequence) else None
    if not names or any(s not in SCENARIOS for s in names) or len(set(names)) != len(names):
        raise ValueError(f"scenarios must be one or more distinct names from {SCENARIOS}, got {scenarios!r}")
    if not (isinstance(episodes, int) and not isinstance(episodes, bool) and 1 <= episodes <= 1000):
        raise ValueError(f"episodes must be an integer in [1, 1000] (per scenario), got {episodes!r}")
    if not (isinstance(seed, int) and not isinstance(seed, bool) and 0 <= seed < 2**62):
        raise ValueError(f"seed must be an integer in [0, 2^62), got {seed!r}")
    config = EnvConfig() if config is None else config
    if not isinstance(config, EnvConfig):
        raise ValueError(f"config must be an EnvConfig or None, got {type(config).__name__}")
    if not isinstance(out, (str, os.PathLike)) or Path(out).is_dir():  # known before the episodes run
        raise ValueError(f"out must be a file path (str or os.PathLike, not a folder), got {out!r}")
    noise = noise_of(noise)
    labeller = None if label is None else make_policy(label, config, seed)  # refused before any episode runs
    collected: list[Episode] = []
    for i, name in enumerate(names):
        collected += run_episodes(policy, name, episodes, seed=seed + 1000 * i, config=config, backend=backend,
                                  storage=storage, arch=arch, num_envs=num_envs, progress=progress, noise=noise,
                                  record_true=labeller is not None and noise.active)
    meta = {"collect": {"seed": seed, "episodes_per_scenario": episodes, "backend": backend, "storage": storage,
                        "arch": arch, "num_envs": num_envs, "seed_rule": "seed + 1000 * scenario index + k",
                        "noise": noise.to_dict()}}
    if labeller is not None:
        actor = collected[0].policy
        collected = relabel(collected, labeller, f"{actor}>{getattr(labeller, 'name', label)}")
        meta["collect"].update({"actor": actor, "label": str(label), "label_view": "true"})
    return write_dataset(out, collected, config, meta)


__all__ = ["collect_dataset", "relabel"]
