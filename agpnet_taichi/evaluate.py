"""The evaluation of the paper's Table I: every policy on every scenario, over the same seeded episodes.

``evaluate`` runs episode k of every (policy, scenario) with seed ``seed + k`` (``rollout.run_episodes``), so
the policies meet the same sites, and summarizes the paper's metrics per (policy, scenario) as the mean and the
population standard deviation (ddof = 0: the spread of the episodes run, not an estimate for unseen ones).
``to_markdown``, ``write_json`` and ``write_csv`` give the table; the JSON layout is documented field by field in
``docs/evaluation.md``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import atomic_write
from .rollout import Episode, _recorded, run_episodes

FORMAT = 1
"""Version of the JSON layout; bumped on any change to its keys or their meaning."""

METRICS = ("volume", "height", "time", "reward", "done_rate")
"""The keys of ``Episode.metrics()`` summarized in the table, in its column order."""

HEADERS = {"volume": "volume (m³)", "height": "height (m)", "time": "time (s)", "reward": "reward",
           "done_rate": "done rate"}
"""Markdown column headers, with the units."""

DIGITS = {"volume": 3, "height": 4, "time": 1, "reward": 2, "done_rate": 2}
"""Decimals shown in the Markdown table (the JSON and CSV keep every digit)."""


@dataclass
class Evaluation:
    """The result of ``evaluate``: ``table[policy][scenario][metric] = {"mean": x, "std": y}``, ``meta`` (how it
    was run) and ``episodes[policy][scenario]`` (the episodes, ordered by k; empty when read from JSON)."""

    table: dict[str, dict[str, dict[str, dict[str, float]]]]
    meta: dict
    episodes: dict[str, dict[str, list[Episode]]] = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The JSON layout: the table's policies at the top level, plus ``"meta"``."""
        return {**self.table, "meta": self.meta}


def _names(value, known: Sequence[str], parameter: str, paths: bool = False) -> list[str]:
    """A name or a list of distinct names out of ``known`` (or, with ``paths``, checkpoint file paths), as a
    list."""
    from .policies import is_checkpoint_path

    names = [value] if isinstance(value, str) else list(value) if isinstance(value, Sequence) else None
    if not names or len(set(names)) != len(names) or any(
            not isinstance(n, str) or (n not in known and not (paths and is_checkpoint_path(n))) for n in names):
        raise ValueError(f"{parameter} must be one or more distinct names from {tuple(known)}"
                         f"{' or checkpoint file paths' if paths else ''}, got {value!r}")
    return names


def check_request(policies, scenarios, episodes, seed, config):
    """What a run of policies over seeded scenario episodes takes, checked: (policy names, scenario names,
    episodes, seed, EnvConfig), or a ValueError naming the parameter."""
    from .env import EnvConfig
    from .policies import NAMES
    from .scenarios import SCENARIOS

    policy_names = _names(policies, NAMES, "policies", paths=True)
    scenario_names = _names(scenarios, SCENARIOS, "scenarios")
    if not (isinstance(episodes, (int, np.integer)) and not isinstance(episodes, bool) and episodes >= 1):
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool)):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    config = EnvConfig() if config is None else config
    if not isinstance(config, EnvConfig):
        raise ValueError(f"config must be an EnvConfig or None, got {type(config).__name__}")
    return policy_names, scenario_names, int(episodes), int(seed), config


def _jsonable(value):
    """``value`` as JSON holds it: tuples as lists, numpy scalars as Python numbers."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def summarize(episodes: Sequence[Episode]) -> dict[str, dict[str, float]]:
    """``{metric: {"mean": x, "std": y}}`` over ``episodes`` (std with ddof = 0)."""
    values = {m: np.array([ep.metrics()[m] for ep in episodes], np.float64) for m in METRICS}
    return {m: {"mean": float(v.mean()), "std": float(v.std(ddof=0))} for m, v in values.items()}


def evaluate(policies, scenarios, episodes: int, seed: int = 0, config=None, backend: str = "taichi",
             storage: str = "ndarray", arch: str = "auto", num_envs: int | None = None, progress: bool = False,
             record_maps=()) -> Evaluation:
    """Run ``episodes`` episodes (seeds ``seed + k``) of every policy in ``policies`` (names from
    ``policies.NAMES``, or checkpoint paths) on every scenario in ``scenarios`` (names from
    ``scenarios.SCENARIOS``) and summarize them. ``record_maps`` (False, True or episode indices) keeps those
    episodes' dH maps in every cell, for the figures. Each (policy, scenario) gets a fresh policy from
    ``make_policy(name, config, seed)``, so the random policy's draws repeat too."""
    from . import __version__

    policy_names, scenario_names, episodes, seed, config = check_request(policies, scenarios, episodes, seed, config)
    # backend, storage and arch are checked by the first simulator, before any episode runs.
    if num_envs is not None and not (isinstance(num_envs, (int, np.integer)) and not isinstance(num_envs, bool)
                                     and 1 <= num_envs <= 4096):
        raise ValueError(f"num_envs must be None or an integer in [1, 4096], got {num_envs!r}")
    _recorded(record_maps, int(episodes))

    table: dict = {}
    runs: dict = {}
    for policy in policy_names:
        table[policy], runs[policy] = {}, {}
        for scenario in scenario_names:
            eps = run_episodes(policy, scenario, int(episodes), seed=int(seed), config=config, backend=backend,
                               storage=storage, arch=arch, num_envs=num_envs, record_maps=record_maps,
                               progress=progress)
            runs[policy][scenario] = eps
            table[policy][scenario] = summarize(eps)
    meta = {"seed": int(seed), "episodes": int(episodes), "scenarios": scenario_names, "policies": policy_names,
            "backend": backend, "storage": storage, "config": _jsonable(dataclasses.asdict(config)),
            "version": __version__, "format": FORMAT}
    return Evaluation(table, meta, runs)


def _cell(stat: dict[str, float], digits: int) -> str:
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def to_markdown(evaluation: Evaluation) -> str:
    """The table as Markdown, laid out as the paper's Table I: one row per policy and scenario, each metric as
    "mean ± std" (population std), units in the header."""
    head = ["policy", "scenario", *(HEADERS[m] for m in METRICS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * len(METRICS)) + "|"]
    for policy, per_scenario in evaluation.table.items():
        for scenario, stats in per_scenario.items():
            cells = [policy, scenario, *(_cell(stats[m], DIGITS[m]) for m in METRICS)]
            lines.append("| " + " | ".join(cells) + " |")
    meta = evaluation.meta
    lines.append("")
    lines.append(f"{meta['episodes']} episodes per cell, seeds {meta['seed']} .. {meta['seed'] + meta['episodes'] - 1}"
                 f", {meta['backend']} backend; std over the episodes (ddof = 0).")
    return "\n".join(lines)


def _check_finite(evaluation: Evaluation) -> None:
    for policy, per_scenario in evaluation.table.items():
        for scenario, stats in per_scenario.items():
            for metric, stat in stats.items():
                for key, value in stat.items():
                    if not math.isfinite(value):
                        raise ValueError(f"table[{policy!r}][{scenario!r}][{metric!r}][{key!r}] must be finite to "
                                         f"be written, got {value!r}")


def write_json(evaluation: Evaluation, path) -> Path:
    """Write the table and ``meta`` as JSON (UTF-8, indented), atomically; returns the path."""
    _check_finite(evaluation)
    text = json.dumps(evaluation.to_dict(), indent=2, ensure_ascii=False, allow_nan=False) + "\n"
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def read_json(path) -> Evaluation:
    """An ``Evaluation`` (table and meta, no episodes) from a file of ``write_json``."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    if not isinstance(data, dict) or not isinstance(data.get("meta"), dict):
        raise ValueError(f"{path}: not an evaluation file (no 'meta' object)")
    if data["meta"].get("format") != FORMAT:
        raise ValueError(f"{path}: format must be {FORMAT}, got {data['meta'].get('format')!r}")
    meta = data.pop("meta")
    return Evaluation(data, meta)


def write_csv(evaluation: Evaluation, path) -> Path:
    """Write one row per policy, scenario and metric (columns policy, scenario, metric, mean, std), atomically;
    floats are written in full (``repr``), so they read back exactly."""
    _check_finite(evaluation)

    def write(tmp: str) -> None:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["policy", "scenario", "metric", "mean", "std"])
            for policy, per_scenario in evaluation.table.items():
                for scenario, stats in per_scenario.items():
                    for metric in METRICS:
                        w.writerow([policy, scenario, metric, repr(stats[metric]["mean"]),
                                    repr(stats[metric]["std"])])

    return atomic_write(path, write)


__all__ = ["FORMAT", "METRICS", "Evaluation", "evaluate", "read_json", "summarize", "to_markdown", "write_csv",
           "write_json"]
