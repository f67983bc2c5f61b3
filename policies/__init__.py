"""Grading policies: SnP, the rule-based expert, the sanity baselines, and trained networks.

A policy has a ``name`` and ``act(obs)``: a batch of observations (B, C, rows, cols) in, actions (B, 2) int64
out, one (p, s) per env. ``make_policy`` builds one by name, or from a checkpoint file. The networks, BC and
checkpoints (``networks``, ``bc``, ``checkpoint``) need torch, imported only when they are used.
"""

from __future__ import annotations

import os
from pathlib import Path

from agpnet_taichi.io import config_dict, config_difference

from .baselines import GreedyPolicy, RandomPolicy
from .snp import SnPConfig, SnPPolicy

POLICIES = ("snp", "random", "greedy")
"""The rule-based policies."""
SHIPPED = {name: Path(__file__).with_name(f"{name}.pt") for name in ("agpnet", "rl_init", "rl_mix")}
"""The trained policies that ship with the package, by name, checkpoints made for ``EnvConfig()``: ``agpnet`` (BC
with DAgger, docs/learning_results.md), ``rl_init`` (PPO from scratch on Init on the light backend, docs/learning_results.md)
and ``rl_mix`` (rl_init fine-tuned by PPO on Edge, Init and Continuous together, docs/learning_results.md: the one that
beats SnP in all three)."""
NAMES = POLICIES + tuple(SHIPPED)
"""Every policy name ``make_policy`` knows."""


def is_checkpoint_path(name) -> bool:
    """Whether ``name`` would be read as a checkpoint by ``make_policy``: a path (str or os.PathLike) to an
    existing file that is not one of the ``NAMES``."""
    return isinstance(name, (str, os.PathLike)) and name not in NAMES and Path(name).is_file()


def shipped_net(name: str, env_config):
    """The ``PolicyNet`` of the shipped policy ``name``. A network depends on the observation alone, so only the
    observation config must match ``env_config``'s (the episode limit, the reward and the scenarios may
    differ; a checkpoint path, by contrast, must match the whole config)."""
    from .checkpoint import load_checkpoint  # loads torch: on first use, as the module docstring says

    net, meta = load_checkpoint(SHIPPED[name])
    diff = config_difference(meta["config"]["observation"], config_dict(env_config)["observation"], "observation")
    if diff:
        raise ValueError(f"policy {name!r} was trained on another observation than env_config's: {diff}")
    return net


def make_policy(name, env_config, seed: int = 0, sample: bool = False):
    """The policy for environments built with ``env_config``: ``name`` is one of ``NAMES`` (``seed`` seeds
    the random policy; a ``SHIPPED`` name loads its checkpoint) or the path of a checkpoint file
    (``checkpoint.save_checkpoint``) of a ``PolicyNet`` made for ``env_config``, which acts by the argmax of its
    heads, or with ``sample`` draws from them (seeded by ``seed``: the policy PPO trains) (``checkpoint.NetworkPolicy``,
    named after the file's stem). ``sample`` leaves the other policies as they are."""
    if not isinstance(sample, bool):
        raise ValueError(f"sample must be a bool, got {sample!r}")
    if name == "snp":
        return SnPPolicy(env_config)
    if name == "random":
        return RandomPolicy(env_config, seed)
    if name == "greedy":
        return GreedyPolicy(env_config)
    if name in SHIPPED or is_checkpoint_path(name):
        from .checkpoint import NetworkPolicy  # loads torch: on first use, as the module docstring says
        if name in SHIPPED:
            return NetworkPolicy(shipped_net(name, env_config), name, sample=sample, seed=seed)
        return NetworkPolicy.from_checkpoint(name, env_config, sample=sample, seed=seed)
    raise ValueError(f"policy must be one of {NAMES} or the path of a checkpoint file, got {name!r}"
                     + (" (no such file)" if isinstance(name, (str, os.PathLike)) else ""))


__all__ = ["NAMES", "POLICIES", "SHIPPED", "shipped_net", "GreedyPolicy", "RandomPolicy", "SnPConfig", "SnPPolicy", "is_checkpoint_path", "make_policy"]
