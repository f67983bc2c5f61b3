"""Benchmark: ``agpnet evaluate`` and PPO's rollouts locally against Ray with 1 and 2 workers, in one run here.

    python scripts/bench_distributed.py                               # snp on init, 16 episodes, Taichi
    python scripts/bench_distributed.py --backend light --episodes 64 --policy agpnet
    python scripts/bench_distributed.py --ppo --rollouts 3            # PPO rollouts of 8 envs x 16 steps, Taichi

With ``--ppo`` it times rollouts instead (``ppo.RolloutWorker.collect`` against ``policies.workers.RolloutPool``
with 1 and 2 workers) at the train defaults' nets and 8 envs, after one untimed rollout (the kernels compile),
and prints the pickled size of the weights each rollout sends.

The local run has one thread (``AGPNET_CPU_THREADS=1``, torch 1 thread), as each Ray worker has (``distributed``:
one CPU a task). Ray starts a local cluster of 2 CPUs; a warm-up evaluation (untimed) starts its worker processes
and compiles their kernels, as the first minutes of a long run would. It prints the wall times, the speed-up of 2
workers over 1, the overhead of Ray over the local run (1 worker against local: task submission, worker
scheduling and the episodes' trip through the object store) and the pickled size of the episodes a shard sends
back. It checks that every run gave the local values.
"""

from __future__ import annotations

import argparse
import os
import pickle
import time

os.environ.setdefault("AGPNET_CPU_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="snp")
    ap.add_argument("--scenario", default="init")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--backend", default="taichi")
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--ppo", action="store_true", help="time PPO rollouts instead of evaluation")
    ap.add_argument("--rollouts", type=int, default=3, help="--ppo: timed rollouts per run")
    ap.add_argument("--num-steps", type=int, default=16, help="--ppo: steps per env and rollout")
    args = ap.parse_args(argv)
    if args.ppo:
        return bench_ppo(args)

    import ray
    import torch

    from agpnet_taichi.experiments.distributed import run_cells
    from agpnet_taichi.experiments.evaluate import evaluate

    torch.set_num_threads(1)
    run = dict(policies=[args.policy], scenarios=[args.scenario], episodes=args.episodes, seed=args.seed,
               backend=args.backend, arch="cpu")
    print(f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}; {args.policy} on {args.scenario}, "
          f"{args.episodes} episodes, {args.backend}")
    evaluate(**{**run, "episodes": 2})  # compiles this process's kernels
    t = time.perf_counter()
    local = evaluate(**run)
    times = {"local": time.perf_counter() - t}
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    evaluate(**{**run, "episodes": 4}, ray="auto", workers=2)  # starts the workers and compiles theirs
    for workers in (1, 2):
        t = time.perf_counter()
        remote = evaluate(**run, ray="auto", workers=workers)
        times[f"{workers} worker{'s' * (workers > 1)}"] = time.perf_counter() - t
        assert remote.values == local.values, f"{workers} workers changed the values"
    shard = run_cells([(args.policy, args.scenario)], args.episodes, args.seed, "auto", workers=1,
                      backend=args.backend, arch="cpu")[(args.policy, args.scenario)]
    size = len(pickle.dumps(shard))
    ray.shutdown()
    print("| run | wall (s) | episodes/s |\n|---|---:|---:|")
    for name, wall in times.items():
        print(f"| {name} | {wall:.2f} | {args.episodes / wall:.2f} |")
    print(f"2 workers / 1 worker: {times['1 worker'] / times['2 workers']:.2f}x; Ray overhead (1 worker - local): "
          f"{times['1 worker'] - times['local']:+.2f} s, {(times['1 worker'] - times['local']) / args.episodes:+.3f} "
          f"s an episode; a shard's {args.episodes} episodes pickle to {size / 1e6:.2f} MB "
          f"({size / args.episodes / 1e3:.1f} kB an episode, observations left out)")
    return 0


def bench_ppo(args) -> int:
    import ray
    import torch

    from agpnet_taichi.env import EnvConfig, GradingVectorEnv
    from agpnet_taichi.policies.networks import PolicyNet, ValueNet
    from agpnet_taichi.policies.ppo import PPOConfig, RolloutWorker
    from agpnet_taichi.policies.workers import RolloutPool

    torch.set_num_threads(1)
    torch.manual_seed(0)
    env = EnvConfig()
    config = PPOConfig(num_envs=8, num_steps=args.num_steps, total_steps=8 * args.num_steps, scenario=args.scenario,
                       backend=args.backend, seed=args.seed)
    policy, value = PolicyNet.for_config(env, norm="group"), ValueNet.for_config(env, norm="group")
    print(f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}; PPO rollouts of 8 envs x {args.num_steps} steps "
          f"on {args.scenario}, {args.backend}, {args.rollouts} timed")

    def timed(collector) -> float:
        collector.reset(args.seed)
        generator = torch.Generator().manual_seed(args.seed)
        collector.collect(args.num_steps, generator, 1)  # compiles
        t = time.perf_counter()
        for k in range(args.rollouts):
            collector.collect(args.num_steps, generator, 2 + k)
        collector.close()
        return (time.perf_counter() - t) / args.rollouts

    times = {"local": timed(RolloutWorker(GradingVectorEnv(8, args.scenario, env, backend=args.backend, arch="cpu",
                                                           autoreset_mode="same_step"), policy, value))}
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    for workers in (1, 2):
        times[f"{workers} worker{'s' * (workers > 1)}"] = timed(RolloutPool("auto", workers, config, env, policy,
                                                                            value))
    ray.shutdown()
    size = len(pickle.dumps((policy.state_dict(), value.state_dict())))
    steps = 8 * args.num_steps
    print("| run | s a rollout | env steps/s |\n|---|---:|---:|")
    for name, seconds in times.items():
        print(f"| {name} | {seconds:.2f} | {steps / seconds:.1f} |")
    print(f"2 workers / 1 worker: {times['1 worker'] / times['2 workers']:.2f}x; Ray overhead (1 worker - local): "
          f"{times['1 worker'] - times['local']:+.2f} s a rollout; the weights each rollout sends pickle to "
          f"{size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
