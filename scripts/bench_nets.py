"""Benchmark: the PPO learner's networks alone, and the bound they put on training steps per second.

    python scripts/bench_nets.py                          # train defaults, one torch thread
    python scripts/bench_nets.py --torch-threads 2

For the networks ``agpnet train --algo rl`` builds by default (a YOLO-lite policy and a ResNet value net, group
norm, for ``EnvConfig()``) and, for comparison, a YOLO-lite value net, it times the rollout's forward pass at B =
``num_envs`` and the update's forward and backward pass at the minibatch size, counts the floating-point
operations of each (``torch.utils.flop_counter``) and prints GFLOP/s. From these and the PPO defaults (8 envs x
64 steps, 4 epochs x 4 minibatches) it prints the networks' time per env step and the SPS they allow with an
environment that costs nothing: the ceiling of the null env of ``bench_train.py`` (which adds the sampling, the
log-probs, GAE and the optimizer). The ratio printed is the value net's share of that time.
"""

from __future__ import annotations

import argparse
import platform
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from agpnet_taichi.env import EnvConfig
from agpnet_taichi.policies.networks import PolicyNet, ValueNet, log_prob_entropy
from agpnet_taichi.policies.train import TrainConfig


def _timed(fn, repeats: int) -> float:
    """Seconds per call of ``fn``, after one untimed call."""
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def _flops(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


def measure(net, obs_rollout, obs_update, actions, repeats: int) -> dict:
    """Rollout forward (no grad) and update forward + backward of ``net``: seconds and FLOPs of each."""
    def forward():
        with torch.no_grad():
            net(obs_rollout)

    def forward_backward():
        out = net(obs_update)
        if isinstance(out, tuple):  # the policy: the PPO update's log-prob and entropy terms
            logp, ent = log_prob_entropy(*out, actions)
            loss = logp.mean() + ent.mean()
        else:
            loss = out.mean()
        net.zero_grad(set_to_none=True)
        loss.backward()

    return {"rollout_s": _timed(forward, 5 * repeats), "rollout_flop": _flops(forward),
            "update_s": _timed(forward_backward, repeats), "update_flop": _flops(forward_backward)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--torch-threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=10, help="timed update passes per network")
    args = ap.parse_args(argv)
    if args.torch_threads < 1 or args.repeats < 1:
        ap.error("--torch-threads and --repeats must be integers >= 1")
    torch.set_num_threads(args.torch_threads)
    train, env_config = TrainConfig(algo="rl", out="unused", total_steps=1), EnvConfig()
    shape, pixels = env_config.observation.shape, env_config.observation.pixels
    minibatch = train.num_envs * train.num_steps // train.num_minibatches
    g = torch.Generator().manual_seed(0)
    obs_rollout, obs_update = (torch.rand((n, *shape), generator=g) for n in (train.num_envs, minibatch))
    for obs in (obs_rollout, obs_update):
        obs[:, 1] = 0.0  # the outside channel: every pixel inside the site
    actions = torch.randint(0, pixels, (minibatch, 2), generator=g)
    nets = {"policy (yolo)": PolicyNet.for_config(env_config, "yolo", norm="group"),
            "value (resnet)": ValueNet.for_config(env_config, "resnet", norm="group"),
            "value (yolo), not the default": ValueNet.for_config(env_config, "yolo", norm="group")}
    print(f"torch {torch.__version__} on {args.torch_threads} thread(s), Python {platform.python_version()}; "
          f"observation {shape}; rollout B = {train.num_envs}, update minibatch {minibatch}")
    print("| network | rollout fwd (ms) | update fwd+bwd (ms) | update GFLOP | GFLOP/s |\n|---|---:|---:|---:|---:|")
    rows = {}
    for name, net in nets.items():
        r = rows[name] = measure(net, obs_rollout, obs_update, actions, args.repeats)
        print(f"| {name} | {r['rollout_s'] * 1e3:.2f} | {r['update_s'] * 1e3:.1f} | {r['update_flop'] / 1e9:.2f} | "
              f"{r['update_flop'] / r['update_s'] / 1e9:.1f} |")
    def per_step(r: dict) -> float:
        """Seconds of one network's passes per env step: a rollout forward per step of the B envs, and the
        update's forward and backward passes of every minibatch of every epoch."""
        return (train.num_steps * r["rollout_s"] + train.update_epochs * train.num_minibatches * r["update_s"]) \
            / (train.num_envs * train.num_steps)

    policy = per_step(rows["policy (yolo)"])
    for value in ("value (resnet)", "value (yolo), not the default"):
        total = policy + per_step(rows[value])
        print(f"policy + {value}: {total * 1e3:.2f} ms of network passes per env step, at most {1 / total:.1f} SPS "
              f"with a free environment")
    print(f"the default value net's share of the network time: "
          f"{per_step(rows['value (resnet)']) / (policy + per_step(rows['value (resnet)'])):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
