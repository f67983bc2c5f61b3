"""Benchmark (not a test): SnP expert episodes per minute, and where the time goes, to size dataset collection
(the paper clones 150 SnP episodes).

    python scripts/bench_snp.py                      # both scales, light and taichi (fields), 3 episodes a scenario
    python scripts/bench_snp.py --scales small --backends light --episodes 2 --scenarios random
    python scripts/bench_snp.py --json snp_bench.json

Scales:
- small: ``EnvConfig()``, whatever its defaults are (when written: a 128 x 192 site at 5 cm and a 192^2-cell view
  down-sampled to 24^2 pixels; the table prints the site and the observation);
- paper: a 600 x 600 site, a (600, 600) view down-sampled 2^3 to 75^2 pixels, 4 x 8 piles (as
  ``scripts/bench_env.py --paper``).

Each (scale, backend, scenario) gets one ``GradingEnv`` (single env, ``arch`` cpu by default); one reset and
one action warm it up (Taichi compiles its kernels there) before the timed episodes, seeded 0 .. episodes - 1.
With several scenarios, an "all" row sums them per (scale, backend): the rate of a dataset that draws its
episodes evenly from them. Episodes differ a lot between scenarios (their lengths vary several-fold), so
compare like with like. The wall time of the timed episodes is split by wrapping, with ``time.perf_counter``
accumulators:
- detection: ``policies.snp.detect_piles``;
- planning: the rest of ``SnPPolicy.act``, plus ``six_legs.plan_action`` (the six legs, called by the env);
- simulation: the rest of ``GradingEnv.step`` (the legs on the soil, the dumper, the metrics, the observation);
- reset: ``GradingEnv.reset`` (scenario, settling, the first observation);
- other: what is left (the episode loop).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import sys
import time
from collections import defaultdict

import numpy as np

from agpnet_taichi import SimConfig, __version__
from agpnet_taichi.env import grading as env_mod
from agpnet_taichi.env import EnvConfig, GradingEnv
from agpnet_taichi.env.scenarios import SCENARIOS, ScenarioConfig
from agpnet_taichi.policies import SnPPolicy
from agpnet_taichi.policies import snp as snp_mod
from agpnet_taichi.sim.observation import ObservationConfig

SCALES = ("small", "paper")
BACKENDS = ("light", "taichi")

TIMES: dict[str, float] = defaultdict(float)
"""Seconds accumulated per wrapped function (reset by ``measure``)."""


def timed(name: str, fn):
    """``fn`` with its wall time added to ``TIMES[name]``."""
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            TIMES[name] += time.perf_counter() - t0
    wrapper.__wrapped__ = fn
    return wrapper


def install_timers() -> None:
    """Wrap the functions whose time is reported, where their callers look them up."""
    snp_mod.detect_piles = timed("detect", snp_mod.detect_piles)  # SnPPolicy.act_one calls the module global
    SnPPolicy.act = timed("policy", SnPPolicy.act)
    env_mod.plan_action = timed("plan_action", env_mod.plan_action)  # GradingCore.step calls the module global
    GradingEnv.step = timed("step", GradingEnv.step)
    GradingEnv.reset = timed("reset", GradingEnv.reset)


def scale_config(scale: str, max_actions: int) -> EnvConfig:
    if scale == "small":
        return dataclasses.replace(EnvConfig(), max_actions=max_actions)
    return EnvConfig(sim=SimConfig.small_dozer(shape=(600, 600)), observation=ObservationConfig(view=(600, 600)),
                     scenario=ScenarioConfig().with_(rows=4, cols=8), max_actions=max_actions)


def run_episode(env: GradingEnv, policy: SnPPolicy, seed: int) -> dict:
    obs, _ = env.reset(seed=seed)
    actions = 0
    while True:
        action = policy.act(obs[None])[0]
        obs, _, terminated, truncated, info = env.step(action)
        actions += 1
        if terminated or truncated:
            return {"seed": seed, "actions": actions, "done": info["done"], "failed": info["failed"],
                    "volume": info["volume"], "time": info["time"], "reward": info["total_reward"]}


def measure(scale: str, backend: str, scenario: str, args) -> dict:
    config = scale_config(scale, args.max_actions)
    storage = "fields" if backend == "taichi" else "ndarray"
    t_build = time.perf_counter()
    env = GradingEnv(scenario, config, backend=backend, arch=args.arch, storage=storage)
    policy = SnPPolicy(config)
    obs, _ = env.reset(seed=args.episodes)  # warm-up (compiles Taichi's kernels), on a seed not timed below
    env.step(policy.act(obs[None])[0])
    warmup = time.perf_counter() - t_build
    TIMES.clear()
    t0 = time.perf_counter()
    episodes = [run_episode(env, policy, seed) for seed in range(args.episodes)]
    wall = time.perf_counter() - t0
    t = dict(TIMES)
    shares = {"detection": t["detect"], "planning": t["policy"] - t["detect"] + t["plan_action"],
              "simulation": t["step"] - t["plan_action"], "reset": t["reset"]}
    shares["other"] = wall - sum(shares.values())
    return summary({"scale": scale, "backend": backend, "storage": storage, "arch": env.sim.arch,
                    "scenario": scenario, "site": list(config.sim.shape), "obs": list(config.observation.shape),
                    "wall_s": wall, "warmup_s": warmup, "seconds": shares, "per_episode": episodes})


def summary(r: dict) -> dict:
    """``r`` with the derived figures: counts, rates and shares of the wall time."""
    episodes, wall = r["per_episode"], r["wall_s"]
    actions = sum(e["actions"] for e in episodes)
    return {**r, "episodes": len(episodes), "actions": actions, "episodes_per_min": 60 * len(episodes) / wall,
            "s_per_action": wall / actions, "share": {k: v / wall for k, v in r["seconds"].items()},
            "done_rate": float(np.mean([e["done"] for e in episodes]))}


def combined(rows: list[dict]) -> dict:
    """The rows of one (scale, backend) over all their scenarios, as one."""
    first = rows[0]
    return summary({**{k: first[k] for k in ("scale", "backend", "storage", "arch", "site", "obs")},
                    "scenario": "all", "wall_s": sum(r["wall_s"] for r in rows),
                    "warmup_s": sum(r["warmup_s"] for r in rows),
                    "seconds": {k: sum(r["seconds"][k] for r in rows) for k in first["seconds"]},
                    "per_episode": [e for r in rows for e in r["per_episode"]]})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=3, help="timed episodes per (scale, backend), >= 1")
    ap.add_argument("--scales", default="small,paper", help=f"comma-separated, of {SCALES}")
    ap.add_argument("--backends", default="light,taichi", help=f"comma-separated, of {BACKENDS} (taichi: fields)")
    ap.add_argument("--max-actions", type=int, default=EnvConfig().max_actions,
                    help="truncate episodes after this many actions, >= 1 (default: EnvConfig's)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated, of {SCENARIOS}")
    ap.add_argument("--arch", default="cpu", help="Taichi arch (cpu, auto, cuda, ...)")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = ap.parse_args(argv)
    scales = [s.strip() for s in args.scales.split(",") if s.strip()]
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    if not scales or any(s not in SCALES for s in scales):
        ap.error(f"--scales must be a comma-separated list of {SCALES}, got {args.scales!r}")
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    if not scenarios or any(s not in SCENARIOS for s in scenarios):
        ap.error(f"--scenarios must be a comma-separated list of {SCENARIOS}, got {args.scenarios!r}")
    if not backends or any(b not in BACKENDS for b in backends):
        ap.error(f"--backends must be a comma-separated list of {BACKENDS}, got {args.backends!r}")
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.max_actions < 1:
        ap.error(f"--max-actions must be >= 1, got {args.max_actions}")

    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(sys.argv[1:] if argv is None else argv)])
    print(f"{command}\n{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}, Python {platform.python_version()}, "
          f"agpnet-taichi {__version__}", flush=True)
    install_timers()
    rows = []
    for scale in scales:
        for backend in backends:
            group = []
            for scenario in scenarios:
                group.append(measure(scale, backend, scenario, args))
                r = group[-1]
                print(f"{scale} {backend} {scenario}: {r['episodes_per_min']:.2f} episodes/min, {r['actions']} "
                      f"actions in {r['wall_s']:.1f} s (warm-up {r['warmup_s']:.1f} s)", flush=True)
            rows += group + ([combined(group)] if len(group) > 1 else [])

    print("\n| scale | backend | scenario | site | obs | episodes | actions | episodes/min | s/action | detection "
          "| planning | simulation | reset | other | done |")
    print("|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        s = r["share"]
        backend = r["backend"] if r["backend"] == "light" else f"{r['backend']} {r['storage']} ({r['arch']})"
        print(f"| {r['scale']} | {backend} | {r['scenario']} | {r['site'][0]} x {r['site'][1]} | {r['obs'][1]}^2 | "
              f"{r['episodes']} | {r['actions']} | {r['episodes_per_min']:.2f} | {r['s_per_action']:.3f} | "
              f"{s['detection']:.1%} | {s['planning']:.1%} | {s['simulation']:.1%} | {s['reset']:.1%} | "
              f"{s['other']:.1%} | {r['done_rate']:.0%} |")
    print(f"\n{command}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"command": command, "cpus": os.cpu_count(), "load": os.getloadavg()[0],
                       "python": platform.python_version(), "agpnet_version": __version__, "results": rows}, f,
                      indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
