"""Diagnostic: how many of a policy's truncated episodes end in a limit cycle.

    python scripts/argmax_cycles.py runs/hybrids/bc/checkpoint.pt runs/hybrids/rlbc/checkpoint.pt --backend light

A deterministic policy (a network's argmax) that meets the same state twice acts the same way twice. A few
actions that lead back to where they started then repeat until the episode runs out of actions and pays -l_u.
For each policy and scenario this runs the evaluation's episodes (episode k reset with seed + k) and counts the
truncated episodes whose last ``--window`` actions hold at most ``--distinct`` different (p, s) pairs.
"""

from __future__ import annotations

import argparse

import numpy as np

from agpnet_taichi.env.scenarios import SCENARIOS
from agpnet_taichi.experiments.rollout import run_episodes


def cycling(actions: list[np.ndarray], window: int, distinct: int) -> bool:
    """Whether the last ``window`` actions hold at most ``distinct`` different (p, s) pairs."""
    tail = np.asarray(actions)[-window:]
    return len(tail) >= window and len({tuple(a) for a in tail}) <= distinct


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("policies", nargs="+", help="policy names or checkpoint files")
    ap.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=["init", "continuous", "edge"])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--backend", choices=("taichi", "light"), default="light")
    ap.add_argument("--window", type=int, default=20, help="the last actions looked at (default 20)")
    ap.add_argument("--distinct", type=int, default=4, help="at most this many different actions (default 4)")
    args = ap.parse_args(argv)
    print("| policy | scenario | truncated | of them in a cycle |\n|---|---|---:|---:|")
    for policy in args.policies:
        for scenario in args.scenario:
            episodes = run_episodes(policy, scenario, args.episodes, seed=args.seed, backend=args.backend)
            truncated = [e for e in episodes if e.truncated]
            cycles = sum(cycling(e.actions, args.window, args.distinct) for e in truncated)
            print(f"| {policy} | {scenario} | {len(truncated)} | {cycles} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
