"""The evaluation of the paper's Table I: every policy on every scenario, over the same seeded episodes.

``evaluate`` runs episode k of every (policy, scenario) with seed ``seed + k`` (``rollout.run_episodes``), so
the policies meet the same sites, and summarizes the paper's metrics per (policy, scenario) as the mean and the
population standard deviation (ddof = 0: the spread of the episodes run, not an estimate for unseen ones).
``to_markdown``, ``write_json`` and ``write_csv`` give the table; the JSON layout is documented field by field in
``docs/evaluation.md``. The JSON keeps every episode's metrics too, so that ``paired`` can compare two policies
episode by episode over one or more such files.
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
from scipy.stats import binomtest

from .. import __version__
from ..env import EnvConfig
from ..env.episode import Episode
from ..env.scenarios import SCENARIOS
from ..env.uncertainty import NoiseConfig, noise_of
from ..io import atomic_write, jsonable
from ..policies import NAMES, POLICIES, SHIPPED, is_checkpoint_path
from .distributed import run_cells
from .rollout import recorded_episodes, run_episodes

FORMAT = 2
"""Version of the JSON layout; bumped on any change to its keys or their meaning."""

READABLE_FORMATS = (1, 2)
"""The layouts ``read_json`` reads: format 1 is format 2 without the per-episode ``"episodes"`` key."""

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
    was run), ``episodes[policy][scenario]`` (the episodes, ordered by k; empty when read from JSON) and
    ``values[policy][scenario][metric]`` (that metric of episode k at index k; empty where unknown)."""

    table: dict[str, dict[str, dict[str, dict[str, float]]]]
    meta: dict
    episodes: dict[str, dict[str, list[Episode]]] = field(default_factory=dict)
    values: dict[str, dict[str, dict[str, list[float]]]] = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The JSON layout: the table's policies at the top level, then ``"episodes"`` (the per-episode values,
        where known) and ``"meta"``."""
        return {**self.table, **({"episodes": self.values} if self.values else {}), "meta": self.meta}


def _names(value, known: Sequence[str], parameter: str, paths: bool = False) -> list[str]:
    """A name or a list of distinct names out of ``known`` (or, with ``paths``, checkpoint file paths), as a
    list."""
    names = [value] if isinstance(value, str) else list(value) if isinstance(value, Sequence) else None
    if not names or len(set(names)) != len(names) or any(
            not isinstance(n, str) or (n not in known and not (paths and is_checkpoint_path(n))) for n in names):
        raise ValueError(f"{parameter} must be one or more distinct names from {tuple(known)}"
                         f"{' or checkpoint file paths' if paths else ''}, got {value!r}")
    return names


def check_request(policies, scenarios, episodes, seed, config):
    """What a run of policies over seeded scenario episodes takes, checked: (policy names, scenario names,
    episodes, seed, EnvConfig), or a ValueError naming the parameter."""
    policy_names = _names(policies, NAMES, "policies", paths=True)
    scenario_names = _names(scenarios, SCENARIOS, "scenarios")
    if not (isinstance(episodes, (int, np.integer)) and not isinstance(episodes, bool) and episodes >= 1):
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0):
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    config = EnvConfig() if config is None else config
    if not isinstance(config, EnvConfig):
        raise ValueError(f"config must be an EnvConfig or None, got {type(config).__name__}")
    return policy_names, scenario_names, int(episodes), int(seed), config


def episode_values(episodes: Sequence[Episode]) -> dict[str, list[float]]:
    """``{metric: [value of episode 0, value of episode 1, ...]}`` over ``episodes``."""
    return {m: [float(ep.metrics()[m]) for ep in episodes] for m in METRICS}


def _stats(values: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    arrays = {m: np.array(v, np.float64) for m, v in values.items()}
    return {m: {"mean": float(v.mean()), "std": float(v.std(ddof=0))} for m, v in arrays.items()}


def summarize(episodes: Sequence[Episode]) -> dict[str, dict[str, float]]:
    """``{metric: {"mean": x, "std": y}}`` over ``episodes`` (std with ddof = 0)."""
    return _stats(episode_values(episodes))


def trained_noise(policy) -> dict | None:
    """The noise a policy learned under, from its checkpoint: ``{"env": ..., "datasets": [...]}`` (the noise of
    the env it stepped in, rl; of each dataset it cloned, bc), each a ``NoiseConfig.to_dict()``; None for the
    rule-based policies. A checkpoint written before noise settings were recorded was trained without noise (no
    command could add any then)."""
    from ..policies.checkpoint import load_checkpoint  # loads torch: on first use, the rule-based policies do without

    if policy in POLICIES:
        return None
    user = load_checkpoint(SHIPPED.get(policy, policy))[1]["user"]
    noise = user.get("noise", {})
    return {"env": NoiseConfig.from_dict(noise.get("env")).to_dict(),
            "datasets": [NoiseConfig.from_dict(d).to_dict() for d in noise.get("datasets", [])]}


def noise_meta(noise, trained: dict) -> dict:
    """The meta keys of an evaluation under ``noise`` of policies trained under ``trained`` ({policy: noise or
    None}): ``noise`` and ``trained_noise``, written only where some noise is involved (an evaluation without them
    ran, and its checkpoints were trained, without noise), so that files of clean evaluations stay as before."""
    noise = noise_of(noise)
    involved = noise.active or any(
        t is not None and any(NoiseConfig.from_dict(d).active for d in [t["env"], *t["datasets"]])
        for t in trained.values())
    return {"noise": noise.to_dict(), "trained_noise": trained} if involved else {}


def evaluate(policies, scenarios, episodes: int, seed: int = 0, config=None, backend: str = "taichi",
             storage: str = "ndarray", arch: str = "auto", num_envs: int | None = None, progress: bool = False,
             record_maps=(), noise=None, sample: bool = False, ray: str | None = None,
             workers: int | None = None) -> Evaluation:
    """Run ``episodes`` episodes (seeds ``seed + k``) of every policy in ``policies`` (names from
    ``policies.NAMES``, or checkpoint paths) on every scenario in ``scenarios`` (names from
    ``scenarios.SCENARIOS``) and summarize them. ``record_maps`` (False, True or episode indices) keeps those
    episodes' dH maps in every cell, for the figures. An episode's result depends on its seed alone (the
    random policy's and a sampled network's draws come from the episode's own generator:
    ``rollout.episode_rng``), not on ``num_envs`` or the order the episodes ran in. ``noise``: a
    ``uncertainty.NoiseConfig`` (None: none) every episode runs under, whatever noise a checkpoint was trained
    under; both are recorded in the meta (``noise_meta``). ``sample``: the network policies draw their actions
    from their heads instead of taking the argmax; recorded in the meta as ``"sample": true``. ``ray``: the
    address of a Ray cluster ("auto": a local one) that runs each cell's episodes in ``workers`` shards
    (``distributed.run_cells``): the table and the values are the local run's, bit for bit; the episodes not
    recorded come back without their observations."""
    policy_names, scenario_names, episodes, seed, config = check_request(policies, scenarios, episodes, seed, config)
    noise = noise_of(noise)
    # backend, storage and arch are checked by the first simulator, before any episode runs.
    if num_envs is not None and not (isinstance(num_envs, (int, np.integer)) and not isinstance(num_envs, bool)
                                     and 1 <= num_envs <= 4096):
        raise ValueError(f"num_envs must be None or an integer in [1, 4096], got {num_envs!r}")
    recorded_episodes(record_maps, int(episodes))

    cells = [(policy, scenario) for policy in policy_names for scenario in scenario_names]
    options = dict(config=config, backend=backend, storage=storage, arch=arch, num_envs=num_envs, noise=noise,
                   sample=sample)
    if ray is None:
        episodes_of = {cell: run_episodes(*cell, int(episodes), seed=int(seed), record_maps=record_maps,
                                          progress=progress, **options) for cell in cells}
    else:
        episodes_of = run_cells(cells, int(episodes), int(seed), ray, workers, record_maps, progress, **options)
    table: dict = {p: {} for p in policy_names}
    runs: dict = {p: {} for p in policy_names}
    values: dict = {p: {} for p in policy_names}
    for (policy, scenario), eps in episodes_of.items():
        runs[policy][scenario], values[policy][scenario] = eps, episode_values(eps)
        table[policy][scenario] = _stats(values[policy][scenario])
    meta = {"seed": int(seed), "episodes": int(episodes), "scenarios": scenario_names, "policies": policy_names,
            "backend": backend, "storage": storage, "config": jsonable(dataclasses.asdict(config), "config"),
            "version": __version__, "format": FORMAT,
            **noise_meta(noise, {p: trained_noise(p) for p in policy_names}), **({"sample": True} if sample else {})}
    return Evaluation(table, meta, runs, values)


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
                 f", {meta['backend']} backend; std over the episodes (ddof = 0).{noise_note(meta)}")
    return "\n".join(lines)


def noise_note(meta: dict) -> str:
    """The caption's note on the noise (" Under noise: ...") where the evaluation ran under noise, else ""."""
    noise = NoiseConfig.from_dict(meta.get("noise"))
    return f" Under noise: {noise.describe()}." if noise.active else ""


def _check_finite(evaluation: Evaluation) -> None:
    for policy, per_scenario in evaluation.table.items():
        for scenario, stats in per_scenario.items():
            for metric, stat in stats.items():
                for key, value in stat.items():
                    if not math.isfinite(value):
                        raise ValueError(f"table[{policy!r}][{scenario!r}][{metric!r}][{key!r}] must be finite to "
                                         f"be written, got {value!r}")
    for policy, per_scenario in evaluation.values.items():
        for scenario, per_metric in per_scenario.items():
            for metric, values in per_metric.items():
                if not all(math.isfinite(v) for v in values):
                    raise ValueError(f"values[{policy!r}][{scenario!r}][{metric!r}] must be finite to be written")


def write_json(evaluation: Evaluation, path) -> Path:
    """Write the table and ``meta`` as JSON (UTF-8, indented), atomically; returns the path."""
    _check_finite(evaluation)
    text = json.dumps(evaluation.to_dict(), indent=2, ensure_ascii=False, allow_nan=False) + "\n"
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def read_json(path) -> Evaluation:
    """An ``Evaluation`` (table, meta and, where the file has them, the per-episode values; no episodes) from a
    file of ``write_json``, of any format in ``READABLE_FORMATS``."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    if not isinstance(data, dict) or not isinstance(data.get("meta"), dict):
        raise ValueError(f"{path}: not an evaluation file (no 'meta' object)")
    if data["meta"].get("format") not in READABLE_FORMATS:
        raise ValueError(f"{path}: format must be one of {READABLE_FORMATS}, got {data['meta'].get('format')!r}")
    meta = data.pop("meta")
    values = data.pop("episodes", {}) if meta["format"] >= 2 else {}
    for policy, per_scenario in values.items():
        for scenario, per_metric in per_scenario.items():
            if (scenario not in data.get(policy, {}) or set(per_metric) != set(METRICS)
                    or any(len(v) != meta.get("episodes") for v in per_metric.values())):
                raise ValueError(f"{path}: episodes[{policy!r}][{scenario!r}] must hold a list of meta.episodes "
                                 f"({meta.get('episodes')!r}) values for each of {METRICS} of a cell of the table")
    return Evaluation(data, meta, values=values)


def sign_test(wins: int, losses: int) -> float:
    """The exact two-sided sign test (``scipy.stats.binomtest`` at p = 0.5): the probability, under even odds, of a
    split of ``wins + losses`` episodes at least as uneven as this one (ties left out; 1 when there is nothing to
    split)."""
    n = wins + losses
    return float(binomtest(wins, n, 0.5).pvalue) if n else 1.0


def _paired_cell(pairs: Sequence[tuple[float, float]]) -> dict:
    base, value = (np.array(v, np.float64) for v in zip(*pairs))
    diff = value - base
    wins, losses = int((diff > 0).sum()), int((diff < 0).sum())
    se = float(diff.std(ddof=1) / math.sqrt(len(diff))) if len(diff) > 1 else None
    return {"n": len(diff), "baseline": float(base.mean()), "policy": float(value.mean()),
            "difference": float(diff.mean()), "se": se, "wins": wins, "losses": losses,
            "ties": len(diff) - wins - losses, "p_sign": sign_test(wins, losses)}


def paired(evaluations: Sequence[Evaluation], baseline: str, metric: str = "reward") -> dict:
    """Every other policy against ``baseline`` episode by episode: ``{policy: {scope: cell}}``, scope each
    scenario and ``"all"`` (the scenarios pooled). The evaluations (say, one per seed set) are pooled: episode k
    of one is the episode of seed ``meta.seed + k``, and the pairs are the (scenario, seed) episodes that both
    the policy and ``baseline`` ran. A cell: ``n`` pairs, the means of ``baseline`` and the
    policy, their ``difference`` (policy minus baseline), its standard error ``se`` (std with ddof = 1 over sqrt
    n; None for one pair), the episodes the policy did better, worse and the same in (``wins``, ``losses``,
    ``ties``, exact comparison), and ``p_sign``, the sign test's two-sided p-value of that split (``sign_test``).
    The evaluations must share backend, storage and ``EnvConfig`` and hold per-episode values; a (scenario,
    seed) met twice is refused. They must also share the noise they ran under (``meta.noise``; none where absent).
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    evaluations = list(evaluations)
    if not evaluations or not all(isinstance(e, Evaluation) for e in evaluations):
        raise ValueError("evaluations must be a non-empty list of Evaluation")
    first = evaluations[0].meta
    pairs: dict = {}
    for i, ev in enumerate(evaluations):
        if baseline not in ev.values:
            raise ValueError(f"evaluation {i} must hold per-episode values of the baseline {baseline!r}, got values "
                             f"of {sorted(ev.values) or 'no policy (a format 1 file?)'}")
        if not isinstance(ev.meta.get("seed"), int):
            raise ValueError(f"evaluation {i} must have an integer meta.seed, got {ev.meta.get('seed')!r}")
        for key in ("backend", "storage", "config", "sample"):  # sampled and argmax actions are two policies
            if ev.meta.get(key) != first.get(key):
                raise ValueError(f"evaluation {i} must have the {key} of evaluation 0 for its episodes to pair")
        if NoiseConfig.from_dict(ev.meta.get("noise")) != NoiseConfig.from_dict(first.get("noise")):
            raise ValueError(f"evaluation {i} must have the noise of evaluation 0 for its episodes to pair (pool "
                             f"only files evaluated under the same --pose-noise and --height-noise)")
        for policy, per_scenario in ev.values.items():
            if policy == baseline:
                continue
            for scenario, per_metric in per_scenario.items():
                if scenario not in ev.values[baseline]:
                    continue
                cell = pairs.setdefault(policy, {}).setdefault(scenario, {})
                for k, (v, b) in enumerate(zip(per_metric[metric], ev.values[baseline][scenario][metric])):
                    seed = ev.meta["seed"] + k
                    if seed in cell:
                        raise ValueError(f"evaluation {i} repeats {scenario} seed {seed} of {policy!r}: each "
                                         f"episode may be paired once")
                    cell[seed] = (b, v)
    if not pairs:
        raise ValueError(f"the evaluations must hold a policy besides {baseline!r} on one of its scenarios")
    out: dict = {}
    for policy, per_scenario in pairs.items():
        out[policy] = {scenario: _paired_cell(list(cell.values())) for scenario, cell in per_scenario.items()}
        if len(per_scenario) > 1:
            out[policy]["all"] = _paired_cell([p for cell in per_scenario.values() for p in cell.values()])
    return out


def paired_markdown(result: dict, baseline: str, metric: str = "reward") -> str:
    """``paired``'s result as a Markdown table, one row per policy and scope."""
    digits = DIGITS[metric]
    lines = [f"| policy | scenario | pairs | {baseline} | policy | difference ± se | better / worse / same | "
             f"sign test p |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for policy, per_scope in result.items():
        for scope, c in per_scope.items():
            se = "–" if c["se"] is None else f"{c['se']:.{digits}f}"
            lines.append(f"| {policy} | {scope} | {c['n']} | {c['baseline']:.{digits}f} | {c['policy']:.{digits}f} | "
                         f"{c['difference']:+.{digits}f} ± {se} | {c['wins']} / {c['losses']} / {c['ties']} | "
                         f"{c['p_sign']:.2g} |")
    lines += ["", f"{HEADERS[metric]}: policy minus {baseline} over the episodes both ran (same scenario and seed); "
                  f"se = std (ddof = 1) / sqrt(pairs); the sign test counts the better and worse episodes."]
    return "\n".join(lines)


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


__all__ = ["FORMAT", "METRICS", "READABLE_FORMATS", "Evaluation", "episode_values", "evaluate", "noise_meta",
           "noise_note", "paired", "paired_markdown", "read_json", "sign_test", "summarize", "to_markdown",
           "trained_noise", "write_csv", "write_json"]
