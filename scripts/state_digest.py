"""A SHA-256 digest of the Taichi vector env's trajectory, for changes that claim bit-identical results.

    python scripts/state_digest.py                       # both storages, Init, Continuous and Edge, 5 envs, 6 steps
    AGPNET_GRAPH=0 python scripts/state_digest.py        # (on a branch that reads it) another launch path

For each storage and scenario it resets a ``GradingVectorEnv`` of ``--envs`` sites with seed 0 and steps it
``--steps`` times, alternating the working actions of ``bench_env.py`` (valid pushes) with uniformly random
pixels (most fail at once, so envs autoreset), and hashes the observations, rewards, terminations, truncations
and every array of the simulator's state after each step. Run it before and after a change: the same digest
means the same trajectories bit for bit (the thread count does not change it). It prints the digest and nothing
else on stdout.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
from pathlib import Path

import numpy as np

from agpnet_taichi.env import EnvConfig, GradingVectorEnv


def _working_actions():
    """``bench_env.working_actions``, loaded from the file beside this one (scripts/ is not a package)."""
    spec = importlib.util.spec_from_file_location("_bench_env", Path(__file__).resolve().parent / "bench_env.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.working_actions


def digest(envs: int, steps: int, storages, scenarios, arch: str) -> str:
    working_actions, h = _working_actions(), hashlib.sha256()
    for storage in storages:
        for scenario in scenarios:
            venv = GradingVectorEnv(envs, scenario, EnvConfig(), backend="taichi", arch=arch, storage=storage)
            obs, _ = venv.reset(seed=0)
            h.update(obs.tobytes())
            rng = np.random.default_rng(1)
            pixels = venv.single_action_space.nvec[0]
            for k in range(steps):
                actions = working_actions(venv.core) if k % 2 == 0 else rng.integers(0, pixels, size=(envs, 2))
                for part in venv.step(actions)[:4]:
                    h.update(np.ascontiguousarray(part).tobytes())
                state = venv.core.sim.get_state()
                for key in sorted(state):
                    if isinstance(state[key], np.ndarray):
                        h.update(key.encode())
                        h.update(np.ascontiguousarray(state[key]).tobytes())
            venv.close()
    return h.hexdigest()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, default=5, help="sites per vector env (default 5)")
    ap.add_argument("--steps", type=int, default=6, help="steps per scenario (default 6)")
    ap.add_argument("--storages", default="ndarray,fields", help="comma list of ndarray, fields")
    ap.add_argument("--scenarios", default="init,continuous,edge", help="comma list of scenarios")
    ap.add_argument("--arch", default="cpu", help="cpu, cuda, vulkan, metal or auto")
    args = ap.parse_args(argv)
    if args.envs < 1 or args.steps < 1:
        ap.error(f"--envs and --steps must be integers >= 1, got {args.envs} and {args.steps}")
    print(digest(args.envs, args.steps, args.storages.split(","), args.scenarios.split(","), args.arch))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
