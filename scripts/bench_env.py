"""Benchmark: environment actions per second (each a full six-leg action), single env against vector env.

    python scripts/bench_env.py                  # small site (128^2 cells, 16^2-pixel view), B in 1, 16, 64
    python scripts/bench_env.py --paper          # the paper's scale: 600^2-cell view down-sampled to 75^2

Each action pushes 2 m straight ahead and comes back 0.5 m to the side (a working pattern, not random pixels,
which mostly fail at once and would flatter the figures). Prints a Markdown table and the ratio of the Taichi
vector env at B = 64 to the single lightweight env (the target is 10).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from agpnet_taichi import SimConfig
from agpnet_taichi.env import EnvConfig, GradingCore, GradingEnv, GradingVectorEnv
from agpnet_taichi.observation import ObservationConfig, world_to_pixel
from agpnet_taichi.scenarios import ScenarioConfig


def working_actions(core: GradingCore) -> np.ndarray:
    """Per env: p 2 m ahead, s 0.5 m to the left of where the machine stands."""
    pose = core.believed_pose()
    f = np.column_stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])])
    left = np.column_stack([-f[:, 1], f[:, 0]])
    targets = np.stack([pose[:, :2] + 2.0 * f, pose[:, :2] + 0.5 * left], axis=1)
    px = world_to_pixel(pose, targets, core.config.observation, core.config.sim.cell_size)
    return np.where(px < 0, 0, px)


def rate(env, core: GradingCore, actions: int, vector: bool) -> float:
    env.reset(seed=0)
    env.step(working_actions(core) if vector else working_actions(core)[0])  # compile
    t0 = time.perf_counter()
    for _ in range(actions):
        a = working_actions(core)
        env.step(a if vector else a[0])
    return actions * core.num_envs / (time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paper", action="store_true", help="600^2-cell site and view, down-sampled 2^3 to 75^2")
    ap.add_argument("--envs", default="1,16,64", help="vector-env batch sizes")
    ap.add_argument("--actions", type=int, default=4, help="timed actions per measurement")
    ap.add_argument("--variants", default="light,taichi ndarray,taichi fields",
                    help="which of: light, taichi ndarray, taichi fields (the single light env always runs)")
    args = ap.parse_args(argv)
    n = 600 if args.paper else 128
    config = EnvConfig(sim=SimConfig.small_dozer(shape=(n, n)), observation=ObservationConfig(view=(n, n)),
                       scenario=ScenarioConfig() if not args.paper else ScenarioConfig().with_(rows=4, cols=8),
                       max_actions=10_000, max_time=1e9)
    print(f"site {n}^2 cells, view {config.observation.shape}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    rows, single = [], {}
    wanted = {v.strip() for v in args.variants.split(",")}
    for backend, storage in (("light", "ndarray"), ("taichi", "ndarray"), ("taichi", "fields")):
        name = backend if backend == "light" else f"{backend} {storage}"
        if name not in wanted and name != "light":
            continue
        env = GradingEnv("init", config, backend=backend, arch="cpu", storage=storage)
        single[name] = rate(env, env.core, args.actions, vector=False)
        rows.append((f"single {name}", 1, single[name]))
        print(rows[-1], flush=True)
        if name not in wanted:
            continue
        for b in (int(x) for x in args.envs.split(",")):
            venv = GradingVectorEnv(b, "init", config, backend=backend, arch="cpu", storage=storage)
            rows.append((f"vector {name}", b, rate(venv, venv.core, args.actions, vector=True)))
            print(rows[-1], flush=True)
    print("\n| env | B | actions/s | / single light |\n|---|---:|---:|---:|")
    for name, b, r in rows:
        print(f"| {name} | {b} | {r:.2f} | {r / single['light']:.2f} |")
    best = max((r for name, b, r in rows if name.startswith("vector taichi") and b == 64), default=float("nan"))
    print(f"\nTaichi vector env at B = 64 / single light env: {best / single['light']:.2f} (target >= 10)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
