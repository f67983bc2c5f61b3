"""The learning curve of an ``agpnet train`` run, from its TensorBoard log: the done share and the reward of the
episodes that ended in each rollout, against env steps, with a running mean.

    python scripts/learning_curve.py runs/rl_init --out docs/results/rl_init/curve.png --csv docs/results/rl_init/curve.csv

The done share (``charts/episodic_done``) is what PPO logs per update: of the training episodes that ended in
that rollout, the share that graded the site. The reward is ``charts/episodic_return``. Both are noisy (8 envs x
64 steps give a few to some tens of episodes per update), so the figure also draws a running mean over
``--window`` updates.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from agpnet_taichi.io import agg_figure
from agpnet_taichi.io import atomic_write

TAGS = {"done": "charts/episodic_done", "reward": "charts/episodic_return", "length": "charts/episodic_length"}


def read_curve(run: Path) -> dict[str, np.ndarray]:
    """{"step", "done", "reward", "length"}: one entry per update that ended an episode."""
    log = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0})
    log.Reload()
    missing = [t for t in TAGS.values() if t not in log.Tags()["scalars"]]
    if missing:
        raise ValueError(f"{run}: the log has no {missing} (PPO logs them since the done share was added)")
    series = {name: {e.step: e.value for e in log.Scalars(tag)} for name, tag in TAGS.items()}
    steps = sorted(set.intersection(*(set(s) for s in series.values())))
    return {"step": np.array(steps), **{k: np.array([v[s] for s in steps]) for k, v in series.items()}}


def running_mean(x: np.ndarray, window: int) -> np.ndarray:
    """The mean of the last ``window`` values at each point (of fewer at the start)."""
    c = np.concatenate([[0.0], np.cumsum(x)])
    n = np.arange(1, len(x) + 1)
    k = np.minimum(n, window)
    return (c[n] - c[n - k]) / k


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="the run folder (agpnet train --out)")
    ap.add_argument("--out", type=Path, required=True, help="the figure (.png)")
    ap.add_argument("--csv", type=Path, help="also write the points here")
    ap.add_argument("--window", type=int, default=10, help="updates in the running mean (default 10)")
    ap.add_argument("--title", default=None)
    args = ap.parse_args(argv)
    if args.window < 1:
        ap.error(f"--window must be >= 1, got {args.window}")
    curve = read_curve(args.run)
    fig = agg_figure((8.0, 3.2), 110)
    for ax, key, label in zip(fig.subplots(1, 2), ("done", "reward"), ("done share of ended episodes", "reward")):
        thousands = curve["step"] / 1000
        ax.plot(thousands, curve[key], ".", ms=2, alpha=0.35, color="tab:blue", label="per update")
        ax.plot(thousands, running_mean(curve[key], args.window), color="tab:blue",
                label=f"running mean of {args.window}")
        ax.set_xlabel("env steps (thousands)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.axes[0].set_ylim(-0.02, 1.02)
    fig.axes[0].legend(loc="upper left", fontsize=8)
    fig.suptitle(args.title or f"{args.run.name}: training episodes", fontsize=10)
    atomic_write(args.out, lambda tmp: fig.savefig(tmp, format="png"))
    if args.csv:
        def write_csv(tmp: str) -> None:
            with open(tmp, "w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(["step", *TAGS])
                writer.writerows(zip(curve["step"].tolist(), *(np.round(curve[k], 6).tolist() for k in TAGS)))

        atomic_write(args.csv, write_csv)
    print(f"{len(curve['step'])} updates, last {args.window}: done {curve['done'][-args.window:].mean():.2f}, "
          f"reward {curve['reward'][-args.window:].mean():.2f}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
