"""Benchmark: training steps per second of ``agpnet train``'s algorithms, against a null environment.

    python scripts/bench_train.py                                   # small scale, light and taichi (ndarray, cpu)
    python scripts/bench_train.py --algos rl,rl+res --updates 4 --scales small,paper
    python scripts/bench_train.py --algos rl --backends taichi --updates 3 --torch-threads 2 --workers 2

Each RL algorithm (rl, rl+bc, rl+cl, rl+res, ...) runs through ``policies.train.train`` (the same learner, run
folder and hooks as ``agpnet train``) twice in one process per backend: once on the real simulator and once on
a NULL vector env, a stand-in with the same spaces that returns a fixed observation, zero rewards and no episode
ends at once. The null env is put in through ``train_ppo``'s ``wrap_env`` hook (the script wraps
``policies.ppo.train_ppo``; nothing is edited): it replaces whatever env PPO would step, so for +res it also
stands in for the residual wrapper (the expert's peeked step and SnP's planning). SPS = env steps / s over the
timed PPO updates (the first ``--warmup`` updates are not timed: Taichi compiles its kernels there);
sim share = 1 - SPS_real / SPS_null is the part of a training step spent in the environment. With ``--workers N``
the real run collects its rollouts in N Ray actors on a local cluster (``agpnet train --workers N``), shut down
before the null run, which stays local.

BC (bc, bc+cl) has no env: it is timed as gradient steps on a small dataset built in a temp dir with
``rollout.run_episodes`` (SnP) + ``dataset.write_dataset`` on the light backend, and reported as samples/s
(gradient steps x batch size / s). The same dataset feeds rl+bc's BC loss.

This is a benchmark, not a test. Torch runs on one thread unless ``--torch-threads`` says otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


import agpnet_taichi.policies.ppo as ppo_mod  # noqa: E402
import agpnet_taichi.policies.train as train_mod  # noqa: E402
from agpnet_taichi import SimConfig  # noqa: E402
from agpnet_taichi.env import EnvConfig  # noqa: E402
from agpnet_taichi.sim.observation import ObservationConfig  # noqa: E402
from agpnet_taichi.env.scenarios import ScenarioConfig  # noqa: E402
from agpnet_taichi.policies.train import ALGOS, TrainConfig, is_rl, train  # noqa: E402
from agpnet_taichi.ray_cluster import require_ray  # noqa: E402


class NullVectorEnv:
    """A vector env with the spaces of ``venv`` that returns one fixed observation, zero rewards and never ends."""

    def __init__(self, venv):
        self.env = venv
        self.num_envs = venv.num_envs
        self.observation_space, self.action_space = venv.observation_space, venv.action_space
        self.single_observation_space = venv.single_observation_space
        self.single_action_space = venv.single_action_space
        self.metadata = getattr(venv, "metadata", {})
        space = self.single_observation_space
        rng = np.random.default_rng(0)
        one = rng.random(space.shape, dtype=np.float32).astype(space.dtype)
        self._obs = np.broadcast_to(one, (self.num_envs, *space.shape)).copy()
        self._zeros = np.zeros(self.num_envs, np.float64)
        self._false = np.zeros(self.num_envs, bool)

    def reset(self, *, seed=None, options=None):
        return self._obs.copy(), {}

    def step(self, actions):
        return self._obs.copy(), self._zeros.copy(), self._false.copy(), self._false.copy(), {}

    def save_state(self) -> dict:
        return {}

    def restore_state(self, state) -> None:
        pass

    def close(self) -> None:
        self.env.close()


_real_train_ppo = ppo_mod.train_ppo
_MODE = {"null": False, "times": []}


def _patched_train_ppo(*args, log=None, wrap_env=None, **kwargs):
    """``train_ppo`` with the null env put in through ``wrap_env`` (in null mode) and every update's metrics
    recorded (cumulative ``time``) for the per-update timing."""
    if _MODE["null"]:
        wrap_env = NullVectorEnv

    def recording_log(step, metrics):
        _MODE["times"].append(float(metrics["time"]))
        if log is not None:
            log(step, metrics)

    return _real_train_ppo(*args, log=recording_log, wrap_env=wrap_env, **kwargs)


ppo_mod.train_ppo = train_mod.train_ppo = _patched_train_ppo  # where policies.train looks it up, and its origin
_SCALE = {"config": None}


def _scale_env_config(config, dataset):
    """``policies.train._env_config`` for the scale being measured: TrainConfig has no EnvConfig of its own
    (EnvConfig() without a dataset, the dataset's with one), so the paper scale is put in here; every algo of a
    scale then trains on the same config (the dataset is built on it too, with a shorter max_actions)."""
    return _SCALE["config"]


train_mod._env_config = _scale_env_config


def env_config_for(scale: str) -> EnvConfig:
    if scale == "small":
        return EnvConfig()
    n = 600  # as scripts/bench_env.py --paper
    return EnvConfig(sim=SimConfig.small_dozer(shape=(n, n)), observation=ObservationConfig(view=(n, n)),
                     scenario=ScenarioConfig().with_(rows=4, cols=8), max_actions=10_000, max_time=1e9)


def build_dataset(folder: Path, config: EnvConfig, episodes: int, actions: int) -> Path:
    from agpnet_taichi.env.dataset import write_dataset
    from agpnet_taichi.experiments.rollout import run_episodes

    cfg = dataclasses.replace(config, max_actions=actions)
    eps = run_episodes("snp", "random", episodes, seed=0, config=cfg, backend="light", arch="cpu")
    return write_dataset(folder / "expert.npz", eps, cfg)


def run_rl(algo, backend, config, dataset, args, folder, null: bool) -> dict:
    cfg = TrainConfig(algo=algo, out=str(folder), total_steps=(args.warmup + args.updates) * args.num_envs
                      * args.num_steps, scenario="random", dataset=str(dataset) if "bc" in algo else None,
                      backend=backend, storage=args.storage, arch=args.arch, num_envs=args.num_envs,
                      num_steps=args.num_steps, num_minibatches=args.num_minibatches,
                      update_epochs=args.update_epochs, max_actions=config.max_actions,
                      checkpoint_every=10**9, workers=None if null else args.workers)
    _MODE["null"], _MODE["times"] = null, []
    t0 = time.perf_counter()
    train(cfg)
    wall = time.perf_counter() - t0
    if cfg.workers is not None:  # the local cluster's daemons would share the cores with the null run
        require_ray().shutdown()
    times = _MODE["times"]
    timed = times[-1] - times[args.warmup - 1] if args.warmup else times[-1]
    steps = args.updates * args.num_envs * args.num_steps
    return {"sps": steps / timed, "timed_s": timed, "wall_s": wall, "update_s": np.diff([0.0, *times]).tolist()}


def run_bc(algo, config, dataset, args, folder) -> dict:
    steps = args.warmup + args.bc_steps
    cfg = TrainConfig(algo=algo, out=str(folder), total_steps=steps, dataset=str(dataset), backend="light",
                      batch_size=args.batch_size, checkpoint_every=10**9, holdout=0.0)
    t0 = time.perf_counter()
    out = train(cfg)
    wall = time.perf_counter() - t0
    sps = out["metrics"]["charts/SPS"]  # gradient steps / s over all steps (CPU torch compiles nothing)
    return {"grad_steps_per_s": sps, "samples_per_s": sps * args.batch_size, "wall_s": wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algos", default="bc,rl,rl+bc,rl+cl,rl+res", help=f"comma list of {ALGOS}")
    ap.add_argument("--backends", default="light,taichi", help="light, taichi (on --arch)")
    ap.add_argument("--arch", default="cpu", help="Taichi's architecture: cpu, cuda, vulkan, metal or auto")
    ap.add_argument("--storage", default="ndarray", choices=("ndarray", "fields"),
                    help="the Taichi backend's storage (default ndarray, the train default)")
    ap.add_argument("--scales", default="small", help="small (EnvConfig()), paper (600^2 site, as bench_env.py)")
    ap.add_argument("--updates", type=int, default=2, help="timed PPO updates per run")
    ap.add_argument("--warmup", type=int, default=1, help="untimed PPO updates (BC: gradient steps) first")
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--num-steps", type=int, default=16)
    ap.add_argument("--num-minibatches", type=int, default=4)
    ap.add_argument("--update-epochs", type=int, default=4)
    ap.add_argument("--bc-steps", type=int, default=20, help="timed BC gradient steps")
    ap.add_argument("--batch-size", type=int, default=64, help="BC batch size")
    ap.add_argument("--dataset-episodes", type=int, default=2)
    ap.add_argument("--dataset-actions", type=int, default=16, help="max actions per dataset episode")
    ap.add_argument("--torch-threads", type=int, default=1)
    ap.add_argument("--workers", type=int, default=None,
                    help="the real run collects its rollouts in this many Ray actors of one CPU each (agpnet train "
                         "--workers, a local cluster); the null run stays local: it measures the learner alone")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    bad = [a for a in algos if a not in ALGOS]
    if bad:
        ap.error(f"unknown algos {bad}; choose from {ALGOS}")
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    scales = [s.strip() for s in args.scales.split(",") if s.strip()]
    torch.set_num_threads(args.torch_threads)
    command = "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    print(f"$ {command}")
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}, torch {torch.__version__} on "
          f"{args.torch_threads} thread(s), Python {platform.python_version()}; PPO batch {args.num_envs} envs x "
          f"{args.num_steps} steps, {args.update_epochs} epochs x {args.num_minibatches} minibatches, "
          f"{args.warmup} warm-up + {args.updates} timed updates", flush=True)
    rows, start = [], time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for scale in scales:
            config = env_config_for(scale)
            _SCALE["config"] = config
            dataset = None
            if any("bc" in a for a in algos):
                t0 = time.perf_counter()
                (tmp / scale).mkdir()
                dataset = build_dataset(tmp / scale, config, args.dataset_episodes, args.dataset_actions)
                print(f"[{scale}] dataset built in {time.perf_counter() - t0:.1f} s", flush=True)
            for algo in algos:
                if not is_rl(algo):
                    r = run_bc(algo, config, dataset, args, tmp / f"{scale}-{algo}")
                    rows.append({"scale": scale, "algo": algo, "backend": "-", **r})
                    print(rows[-1], flush=True)
                    continue
                for backend in backends:
                    r = {}
                    for null in (False, True):
                        name = f"{scale}-{algo}-{backend}-{'null' if null else 'real'}"
                        r["null" if null else "real"] = run_rl(algo, backend, config, dataset, args, tmp / name, null)
                    rows.append({"scale": scale, "algo": algo, "backend": backend, "sps_real": r["real"]["sps"],
                                 "sps_null": r["null"]["sps"], "sim_share": 1 - r["real"]["sps"] / r["null"]["sps"],
                                 "wall_s": r["real"]["wall_s"] + r["null"]["wall_s"], "detail": r})
                    print({k: v for k, v in rows[-1].items() if k != "detail"}, flush=True)
    total = time.perf_counter() - start
    print("\n| scale | algo | backend | SPS real | SPS null | sim share | run wall s (real + null) |")
    print("|---|---|---|---:|---:|---:|---:|")
    for r in rows:
        if "sps_real" in r:
            print(f"| {r['scale']} | {r['algo']} | {r['backend']} | {r['sps_real']:.1f} | {r['sps_null']:.1f} | "
                  f"{100 * r['sim_share']:.0f} % | {r['wall_s']:.1f} |")
        else:
            print(f"| {r['scale']} | {r['algo']} | (no env) | {r['samples_per_s']:.0f} samples/s "
                  f"({r['grad_steps_per_s']:.2f} grad steps/s, batch {args.batch_size}) | - | - | {r['wall_s']:.1f} |")
    print(f"\nload average at end {os.getloadavg()[0]:.2f}; total wall {total:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"command": command, "args": vars(args), "rows": rows,
                                               "wall_s": total}, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
