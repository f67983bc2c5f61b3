"""Grading policies: SnP, the rule-based expert, and the sanity baselines; the learners follow (issue 5).

A policy has a ``name`` and ``act(obs)``: a batch of observations (B, C, rows, cols) in, actions (B, 2) int64
out, one (p, s) per env. ``make_policy`` builds one by name.
"""

from __future__ import annotations

from .baselines import GreedyPolicy, RandomPolicy
from .snp import SnPConfig, SnPPolicy

POLICIES = ("snp", "random", "greedy")


def make_policy(name: str, env_config, seed: int = 0):
    """The policy called ``name`` (one of ``POLICIES``) for environments built with ``env_config``; ``seed``
    seeds the random policy."""
    if name == "snp":
        return SnPPolicy(env_config)
    if name == "random":
        return RandomPolicy(env_config, seed)
    if name == "greedy":
        return GreedyPolicy(env_config)
    raise ValueError(f"policy must be one of {POLICIES}, got {name!r}")


__all__ = ["POLICIES", "GreedyPolicy", "RandomPolicy", "SnPConfig", "SnPPolicy", "make_policy"]
