"""Fidelity study: the Taichi simulator against the paper's lightweight one (``agpnet fidelity``).

For every policy, scenario and seeded episode k (reset with ``seed + k``):

1. Closed loop: the policy runs its own episodes on each backend (``evaluate.evaluate``); the paper's metrics per
   backend, and whether the ranking of the policies by each metric changes between the simulators.
2. Same actions: the actions of the policy's **taichi** episode are replayed on both backends from the same
   seeded reset (``replay_actions``), and per step the dH maps (H - H_des) of the two are compared with the
   height metrics of ``hardware.compare`` (RMSE, MAE, bias = taichi - light, p95), with the volume left above
   the target (the env's ``info["volume"]``) and the machine time of each action in each. With ``reverse`` the
   actions of the policy's **light** episode are replayed on both too.

A reset draws the scenario from the seed alone and deposits its piles in whole quanta, identically in both
backends; then the Taichi backend settles them to the angle of repose (``scenarios.apply_scenario``) while the
light one has no slippage and keeps them as deposited. So the two do **not** start from the same heights
(``initial_rmse`` > 0 where a pile is steeper than repose; the volume is the same). To separate the blade models
from that, the taichi actions are also replayed on light from taichi's settled start (``same_start``). The
dozer's poses follow from the actions alone (the planner, shared by both backends), so a replayed action fails or
runs in both alike. The replay on the backend an
episode came from reproduces it (``reproduces``: its final volume and total reward equal the closed-loop ones).

Machine time: the Taichi backend's forward speed falls linearly with the blade's load, from
``machine.forward_speed`` (empty) to ``machine.loaded_speed`` (at J1265 capacity); the light backend uses the same
formula on the load its lanes carry (``backends.light``). Turns, reversing and blade-up driving take the same constant-speed time in both
(``substeps.plan_leg``).

``FidelityReport.data`` is deterministic (the same seed gives the same data); the wall-clock timings are kept
apart, in ``FidelityReport.wall`` (the JSON's ``"wall"`` key).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..env import EnvConfig, GradingEnv
from ..hardware.compare import bias, mae, p95, rmse
from ..io import agg_figure, atomic_write, jsonable
from .evaluate import DIGITS, HEADERS, METRICS, check_request, evaluate

BACKENDS = ("taichi", "light")
"""The two simulators compared: the first is the reference in every difference (taichi - light)."""
FORMAT = 1
"""Version of the JSON layout."""
MAP_METRICS = ("rmse", "mae", "bias", "p95")
"""Per-step height metrics between the two backends' maps (``hardware.compare``; bias = taichi - light)."""
CLIP_PERCENTILE = 99.5
"""The difference figure's colour limits: this percentile of |value| (the light ridges are spikes)."""
HIGHER_IS_BETTER = {"volume": False, "height": False, "time": False, "reward": True, "done_rate": True}
"""How each of the paper's metrics ranks the policies."""


# --------------------------------------------------------------------------------------------------------------
# Replay


@dataclass
class Trace:
    """An action sequence run on one backend from a seeded reset. Index t of the maps and volumes runs over the
    states: before each action and after the last (T + 1); of the durations over the actions (T)."""

    backend: str
    scenario: str
    seed: int
    actions: np.ndarray
    """(T, 2) int64."""
    maps: np.ndarray
    """(T + 1, H, W) float32 dH = H - H_des."""
    volumes: np.ndarray
    """(T + 1,) volume left above the target (plus the grade tolerance), m^3."""
    durations: np.ndarray
    """(T,) machine time of each action (s)."""
    total_reward: float
    ended_at: int | None
    """The number of actions after which this backend's env terminated or truncated (None: it never did); the
    actions after it are still run."""
    start: np.ndarray | None = None
    """(H, W) float64: the heights H the actions started from."""


def replay_actions(actions, scenario: str, seed: int, config=None, backend: str = "taichi",
                   arch: str = "auto", start=None) -> Trace:
    """Reset a ``GradingEnv`` of ``backend`` with ``seed`` and run ``actions`` ((T, 2) ints) in order, all of
    them, recording dH, the volume left and each action's machine time. ``start`` ((H, W) heights, e.g. another
    trace's ``start``) replaces the reset's heights (the scenario, pose, target and dumps stay the seed's; the
    soil to grade is measured on ``start``)."""
    config = EnvConfig() if config is None else config
    a = np.asarray(actions)
    if a.ndim != 2 or a.shape[1] != 2 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"actions must be integers of shape (T, 2), got {a.dtype} {a.shape}")
    env = GradingEnv(scenario, config, backend=backend, arch=arch)
    _, info = env.reset(seed=int(seed))
    if start is not None:
        core = env.core
        env.sim.set_heights(np.asarray(start, np.float64)[None])
        volume, height = core._metrics()
        core.volume[0], core.height[0] = volume[0], height[0]
        core.to_grade[0] = core.volume[0]
        info = core.info(0, [])
    initial = env.sim.heights()[0].astype(np.float64)

    def dh() -> np.ndarray:
        return (env.sim.heights()[0] - env.sim.target()[0]).astype(np.float32)

    maps, volumes, durations = [dh()], [float(info["volume"])], []
    elapsed, total, ended = float(info["time"]), 0.0, None
    for t, action in enumerate(a.astype(np.int64)):
        _, reward, terminated, truncated, info = env.step(action)
        maps.append(dh())
        volumes.append(float(info["volume"]))
        durations.append(float(info["time"]) - elapsed)
        elapsed = float(info["time"])
        total += float(reward)
        if ended is None and (terminated or truncated):
            ended = t + 1
    return Trace(backend, scenario, int(seed), a.astype(np.int64).reshape(-1, 2), np.stack(maps),
                 np.array(volumes), np.array(durations), total, ended, initial)


def compare_traces(a: Trace, b: Trace) -> dict:
    """Per state t, ``MAP_METRICS`` of a's map against b's (a - b), both volumes and both action times."""
    if a.actions.shape != b.actions.shape or not np.array_equal(a.actions, b.actions):
        raise ValueError("the traces must run the same actions")
    per = {m: [f(x, y) for x, y in zip(a.maps, b.maps)] for m, f in
           (("rmse", rmse), ("mae", mae), ("bias", bias), ("p95", p95))}
    return {**per, "volume": {a.backend: a.volumes.tolist(), b.backend: b.volumes.tolist()},
            "action_time": {a.backend: a.durations.tolist(), b.backend: b.durations.tolist()},
            "ended_at": {a.backend: a.ended_at, b.backend: b.ended_at}}


def _pair_summary(steps: dict, actions: int) -> dict:
    out = {"actions": actions, "initial_rmse": steps["rmse"][0], "final_rmse": steps["rmse"][-1],
           "mean_rmse": float(np.mean(steps["rmse"])), "max_rmse": float(np.max(steps["rmse"])),
           "final_bias": steps["bias"][-1]}
    for name in BACKENDS:
        times = steps["action_time"][name]
        out[f"final_volume_{name}"] = steps["volume"][name][-1]
        out[f"time_{name}"] = float(np.sum(times))
        out[f"time_per_action_{name}"] = float(np.mean(times)) if times else 0.0
    return out


# --------------------------------------------------------------------------------------------------------------
# Rankings


def rankings(metrics: dict[str, dict[str, dict[str, float]]], names: Sequence[str] = tuple(HIGHER_IS_BETTER)) -> dict:
    """``metrics[backend][policy][metric]`` (two backends, the same policies) -> per metric the policies ranked
    best first on each backend and whether the order differs: ``{metric: {"rankings": {backend: [...]},
    "changed": bool}}``. Ties keep the order the policies are listed in."""
    backends = list(metrics)
    if len(backends) != 2:
        raise ValueError(f"metrics must hold two backends, got {backends}")
    policies = list(metrics[backends[0]])
    if sorted(policies) != sorted(metrics[backends[1]]):
        raise ValueError("both backends must rank the same policies")
    out = {}
    for m in names:
        sign = -1.0 if HIGHER_IS_BETTER.get(m, False) else 1.0
        ranked = {b: sorted(policies, key=lambda p, b=b: (sign * float(metrics[b][p][m]), policies.index(p)))
                  for b in backends}
        out[m] = {"rankings": ranked, "changed": ranked[backends[0]] != ranked[backends[1]]}
    return out


# --------------------------------------------------------------------------------------------------------------
# The report


@dataclass
class FidelityReport:
    data: dict
    """Deterministic: the same arguments and seed give the same data."""
    wall: dict
    """Wall-clock seconds of each part (not deterministic)."""
    final_maps: dict = field(default_factory=dict, repr=False)
    """The final dH map of each backend of the first replayed episode (for the difference figure), and its
    label."""
    volume_curves: list = field(default_factory=list, repr=False)
    """(policy, scenario, k, {backend: volumes}) of every same-actions replay (taichi's actions)."""

    def to_dict(self) -> dict:
        return {**self.data, "wall": self.wall}


def fidelity_report(policies=("snp", "agpnet"), scenarios=("init", "continuous", "edge"), episodes: int = 5,
                    seed: int = 0, config=None, arch: str = "auto", reverse: bool = True) -> FidelityReport:
    """Run the comparison of the module docstring; every argument is checked before anything runs."""
    policy_names, scenario_names, episodes, seed, config = check_request(policies, scenarios, episodes, seed, config)

    wall: dict = {"closed_loop": {}, "replay": {b: 0.0 for b in BACKENDS}}
    closed = {}
    for b in BACKENDS:
        t0 = time.perf_counter()
        closed[b] = evaluate(policy_names, scenario_names, episodes, seed=seed, config=config, backend=b,
                             arch=arch)
        wall["closed_loop"][b] = time.perf_counter() - t0

    directions = [("taichi", "same_actions")] + ([("light", "reverse")] if reverse else [])
    pairs: dict = {key: {} for _, key in directions}
    report = FidelityReport({}, wall)
    for source, key in directions:
        for policy in policy_names:
            pairs[key][policy] = {}
            for scenario in scenario_names:
                runs = []
                for k, ep in enumerate(closed[source].episodes[policy][scenario]):
                    traces = {}
                    for b in BACKENDS:
                        t0 = time.perf_counter()
                        traces[b] = replay_actions(ep.actions, scenario, ep.seed, config, backend=b, arch=arch)
                        wall["replay"][b] += time.perf_counter() - t0
                    steps = compare_traces(traces["taichi"], traces["light"])
                    own = traces[source]
                    summary = _pair_summary(steps, ep.length)
                    if key == "same_actions":  # light from taichi's settled start: the blade models alone
                        t0 = time.perf_counter()
                        alike = replay_actions(ep.actions, scenario, ep.seed, config, backend="light", arch=arch,
                                               start=traces["taichi"].start)
                        wall["replay"]["light"] += time.perf_counter() - t0
                        same = compare_traces(traces["taichi"], alike)
                        steps["same_start"] = {m: same[m] for m in MAP_METRICS}
                        steps["same_start"]["volume_light"] = same["volume"]["light"]
                        summary.update({"same_start_initial_rmse": same["rmse"][0],
                                        "same_start_mean_rmse": float(np.mean(same["rmse"])),
                                        "same_start_final_rmse": same["rmse"][-1],
                                        "same_start_final_volume_light": same["volume"]["light"][-1]})
                    summary["reproduces"] = bool(own.volumes[-1] == ep.volume
                                                 and math.isclose(own.total_reward, ep.total_reward,
                                                                  rel_tol=1e-12, abs_tol=1e-12))
                    runs.append({"seed": ep.seed, "summary": summary, "steps": steps})
                    if key == "same_actions":
                        report.volume_curves.append((policy, scenario, k,
                                                     {b: traces[b].volumes for b in BACKENDS}))
                        if not report.final_maps:
                            report.final_maps = {"label": f"{policy} on {scenario}, seed {ep.seed}, "
                                                          f"after {ep.length} actions (taichi's)",
                                                 **{b: traces[b].maps[-1] for b in BACKENDS}}
                pairs[key][policy][scenario] = {"episodes": runs, "mean": _mean_summary(runs)}

    means = {b: {p: {m: float(np.mean([closed[b].table[p][s][m]["mean"] for s in scenario_names]))
                     for m in METRICS} for p in policy_names} for b in BACKENDS}
    ranks = {"all": rankings(means, METRICS)}
    for s in scenario_names:
        ranks[s] = rankings({b: {p: {m: closed[b].table[p][s][m]["mean"] for m in METRICS} for p in policy_names}
                             for b in BACKENDS}, METRICS)
    report.data = {
        "meta": {"policies": policy_names, "scenarios": scenario_names, "episodes": episodes, "seed": seed,
                 "backends": list(BACKENDS), "arch": arch, "reverse": bool(reverse),
                 "max_actions": config.max_actions, "version": __version__, "format": FORMAT,
                 "speed": {"taichi": "load-dependent forward speed (forward_speed empty to loaded_speed at "
                                     "capacity)", "light": "the same formula on the load its lanes carry"}},
        "closed_loop": {b: closed[b].table for b in BACKENDS},
        "closed_loop_mean": means,
        "rankings": ranks,
        **pairs,
    }
    return report


def _mean_summary(runs: list[dict]) -> dict:
    keys = [k for k, v in runs[0]["summary"].items() if not isinstance(v, bool)]
    out = {k: float(np.mean([r["summary"][k] for r in runs])) for k in keys}
    out["reproduces"] = all(r["summary"]["reproduces"] for r in runs)
    return out


# --------------------------------------------------------------------------------------------------------------
# Output


def to_markdown(report: FidelityReport) -> str:
    d = report.data
    meta = d["meta"]
    lines = ["# Fidelity: taichi against light", "",
             f"{meta['episodes']} episodes per policy and scenario, seeds {meta['seed']} .. "
             f"{meta['seed'] + meta['episodes'] - 1}, max {meta['max_actions']} actions; RMSE, bias of the dH maps "
             "(taichi - light, mm), volume left (m³), machine time per action (s; both backends: load-dependent "
             "speed)."]
    for key, title in (("same_actions", "Taichi's actions replayed on both"), ("reverse", "Light's actions "
                                                                                         "replayed on both")):
        if key not in d:
            continue
        lines += ["", f"## {title}", "",
                  "| policy | scenario | actions | initial RMSE | mean RMSE | final RMSE | final bias | volume taichi "
                  "| volume light | s/action taichi | s/action light | replay reproduces |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
        for policy, per in d[key].items():
            for scenario, cell in per.items():
                m = cell["mean"]
                lines.append(f"| {policy} | {scenario} | {m['actions']:.1f} | {m['initial_rmse'] * 1e3:.3f} | "
                             f"{m['mean_rmse'] * 1e3:.2f} | {m['final_rmse'] * 1e3:.2f} | "
                             f"{m['final_bias'] * 1e3 + 0.0:.2f} | {m['final_volume_taichi']:.3f} | "
                             f"{m['final_volume_light']:.3f} | {m['time_per_action_taichi']:.2f} | "
                             f"{m['time_per_action_light']:.2f} | {'yes' if m['reproduces'] else 'NO'} |")
        if key == "same_actions":
            lines += ["", "Light from taichi's settled start (the same actions; the blade models alone):", "",
                      "| policy | scenario | initial RMSE | mean RMSE | final RMSE | volume taichi | volume light |",
                      "|---|---|---:|---:|---:|---:|---:|"]
            for policy, per in d[key].items():
                for scenario, cell in per.items():
                    m = cell["mean"]
                    lines.append(f"| {policy} | {scenario} | {m['same_start_initial_rmse'] * 1e3:.3f} | "
                                 f"{m['same_start_mean_rmse'] * 1e3:.2f} | {m['same_start_final_rmse'] * 1e3:.2f} | "
                                 f"{m['final_volume_taichi']:.3f} | {m['same_start_final_volume_light']:.3f} |")
    lines += ["", "## Closed loop: each policy's own episodes on each backend", "",
              "| policy | scenario | " + " | ".join(f"{HEADERS[m]} taichi / light" for m in METRICS) + " |",
              "|---|---|" + "---:|" * len(METRICS)]
    for policy, per in d["closed_loop"]["taichi"].items():
        for scenario, stats in per.items():
            other = d["closed_loop"]["light"][policy][scenario]
            cells = [f"{stats[m]['mean']:.{DIGITS[m]}f} / {other[m]['mean']:.{DIGITS[m]}f}" for m in METRICS]
            lines.append(f"| {policy} | {scenario} | " + " | ".join(cells) + " |")
    lines += ["", "## Rankings (best first; means over the scenarios)", "",
              "| metric | taichi | light | changed |", "|---|---|---|---|"]
    for m, r in d["rankings"]["all"].items():
        lines.append(f"| {m} | {', '.join(r['rankings']['taichi'])} | {', '.join(r['rankings']['light'])} | "
                     f"{'yes' if r['changed'] else 'no'} |")
    per_scenario = [f"{s}: {', '.join(m for m, r in ranks.items() if r['changed']) or 'none'}"
                    for s, ranks in d["rankings"].items() if s != "all"]
    lines += ["", "Metrics whose ranking changes per scenario: " + "; ".join(per_scenario) + "."]
    w = report.wall
    lines += ["", f"Wall clock (s): closed loop taichi {w['closed_loop']['taichi']:.1f}, light "
                  f"{w['closed_loop']['light']:.1f}; replays taichi {w['replay']['taichi']:.1f}, light "
                  f"{w['replay']['light']:.1f}."]
    return "\n".join(lines)


def _write_text(path, text: str) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def write_json(report: FidelityReport, path) -> Path:
    text = json.dumps(jsonable(report.to_dict(), "report"), indent=2, ensure_ascii=False, allow_nan=False) + "\n"
    return _write_text(path, text)


def difference_figure(report: FidelityReport, config, path, *, dpi: float = 80) -> Path:
    """The final dH of each backend (one scale) and taichi - light (a symmetric scale) of the first replayed
    episode."""
    def limit(x) -> float:  # robust: the light backend's ridges are tall spikes that would wash out the rest
        return max(float(np.percentile(np.abs(x), CLIP_PERCENTILE)), 1e-6)

    fm = report.final_maps
    diff = fm["taichi"].astype(np.float64) - fm["light"]
    lim_h, lim_d = limit(np.stack([fm["taichi"], fm["light"]])), limit(diff)
    width, height = config.sim.extent
    fig = agg_figure((11, 3.6 * height / width + 1.2), dpi)
    axes = fig.subplots(1, 3, squeeze=False)[0]
    for ax, (title, img, lim, cmap) in zip(axes, (("taichi dH", fm["taichi"], lim_h, "BrBG_r"),
                                                  ("light dH", fm["light"], lim_h, "BrBG_r"),
                                                  ("taichi - light", diff, lim_d, "RdBu_r"))):
        im = ax.imshow(img, origin="lower", extent=(0, width, 0, height), cmap=cmap, vmin=-lim, vmax=lim,
                       interpolation="nearest")
        ax.set_title(title, fontsize="small")
        ax.tick_params(labelsize="x-small")
        fig.colorbar(im, ax=ax, location="bottom", shrink=0.8, label="m")
    fig.suptitle(f"{fm['label']}; colours clipped at the {CLIP_PERCENTILE:g}th percentile of |value|",
                 fontsize="small")
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


def volume_figure(report: FidelityReport, path, *, dpi: float = 80) -> Path:
    """Volume left per step of every same-actions replay: one panel per (policy, scenario), taichi solid and
    light dashed, one colour per episode."""
    cells = list(dict.fromkeys((p, s) for p, s, _, _ in report.volume_curves))
    cols = min(3, len(cells))
    rows = math.ceil(len(cells) / cols)
    fig = agg_figure((4.0 * cols, 3.0 * rows), dpi)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, cell in zip(axes, cells):
        for p, s, k, vols in report.volume_curves:
            if (p, s) != cell:
                continue
            colour = f"C{k % 10}"
            ax.plot(vols["taichi"], color=colour, label="taichi" if k == 0 else None)
            ax.plot(vols["light"], color=colour, linestyle="--", label="light" if k == 0 else None)
        ax.set_title(f"{cell[0]} on {cell[1]} (taichi's actions)", fontsize="small")
        ax.set_xlabel("actions", fontsize="small")
        ax.set_ylabel("volume left (m³)", fontsize="small")
        ax.tick_params(labelsize="x-small")
        ax.legend(fontsize="x-small")
    for ax in axes[len(cells):]:
        ax.set_visible(False)
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


def write_report(report: FidelityReport, config, out_dir) -> list[Path]:
    """``out_dir/fidelity.md``, ``fidelity.json``, ``fidelity_difference.png`` and ``fidelity_volume.png``."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out must be a folder (or not exist yet), got the file {out}")
    return [_write_text(out / "fidelity.md", to_markdown(report) + "\n"), write_json(report, out / "fidelity.json"),
            difference_figure(report, config, out / "fidelity_difference.png"),
            volume_figure(report, out / "fidelity_volume.png")]


__all__ = ["BACKENDS", "FORMAT", "MAP_METRICS", "FidelityReport", "Trace", "compare_traces", "difference_figure",
           "fidelity_report", "rankings", "replay_actions", "to_markdown", "volume_figure", "write_json",
           "write_report"]
