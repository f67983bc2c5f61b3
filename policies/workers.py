"""PPO's rollout workers on Ray (``agpnet train --workers N``): N actors, each stepping a contiguous shard of the
vector env with the learner's latest weights; the learner updates on their rollouts side by side.

Env i of the whole batch is env i - first of the shard that holds it, reset with seed + i and playing the scenario
it plays locally, so the shards together step the local run's envs. With one worker the rollout's draws come
from the learner's own generator (its state travels to the actor and back), so the run equals the local one bit
for bit: a network's forward pass is the same on any number of threads here (tested). With several, shard k
draws from a generator seeded by (seed, update, k), since the draws of one generator cannot be split.

A worker that dies is started again: its shard is reset with seeds drawn from (seed, update, k) and its rollout
collected anew. That changes the run from what it would have been (a new episode replaces the lost one), so the
pool warns and counts it in ``restarts`` (the ``workers/restarts`` chart of the run's log).
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from agpnet_taichi.env import GradingVectorEnv
from agpnet_taichi.env.scenarios import scenario_names
from agpnet_taichi.ray_cluster import connect, shards, use_task_cpus

from .networks import PolicyNet, ValueNet
from .ppo import Rollout, RolloutWorker


def _shard_seed(seed: int, iteration: int, k: int) -> int:
    """A seed for shard k's draws (or restart) at update ``iteration``, from the run's seed."""
    return int(np.random.SeedSequence([seed, iteration, k]).generate_state(1, np.uint64)[0] >> 1)


class _Shard:
    """A Ray actor's state: a ``RolloutWorker`` on envs first .. first + n - 1 of the batch, with copies of the
    nets."""

    def __init__(self, ppo_config, env_config, first: int, n: int, policy_args: dict, value_args: dict, noise):
        use_task_cpus()
        names = scenario_names(ppo_config.scenario)
        turned = names[first % len(names):] + names[:first % len(names)]  # local env j plays global env first + j's
        envs = GradingVectorEnv(n, turned, env_config, backend=ppo_config.backend, arch=ppo_config.arch,
                                storage=ppo_config.storage, autoreset_mode="same_step")
        if noise is not None and noise.active:
            envs = noise.wrap_vector(envs)
        self.worker = RolloutWorker(envs, PolicyNet(**policy_args), ValueNet(**value_args))

    def reset(self, seed: int) -> None:
        self.worker.reset(seed)

    def save_state(self):
        return self.worker.save_state()

    def restore_state(self, env_state, obs) -> None:
        self.worker.restore_state(env_state, obs)

    def collect(self, weights, num_steps: int, generator_state):
        policy, value = weights
        self.worker.policy_net.load_state_dict(policy)
        self.worker.value_net.load_state_dict(value)
        generator = torch.Generator()
        generator.set_state(generator_state)
        roll = self.worker.collect(num_steps, generator)
        return roll, generator.get_state()


class RolloutPool:
    """``workers`` Ray actors on the cluster at ``address`` (``ray_cluster.connect``), each holding one CPU (its
    torch and Taichi threads) and a shard of ``ppo_config.num_envs`` envs; the ``RolloutWorker`` interface, so
    ``ppo.train_ppo(..., workers=pool)`` runs with it."""

    def __init__(self, address: str, workers: int, ppo_config, env_config, policy_net: PolicyNet,
                 value_net: ValueNet, noise=None):
        if not (isinstance(workers, int) and not isinstance(workers, bool) and 1 <= workers <= ppo_config.num_envs):
            raise ValueError(f"workers must be an integer in [1, num_envs = {ppo_config.num_envs}], got {workers!r}")
        self.ray = connect(address)
        self.config, self.env_config, self.noise = ppo_config, env_config, noise
        self.policy_net, self.value_net = policy_net, value_net
        self.shards = shards(ppo_config.num_envs, workers)
        self.actors = [self._start(k) for k in range(workers)]
        self.restarts = 0
        self.seed = ppo_config.seed

    def _start(self, k: int):
        first, n = self.shards[k]
        actor = self.ray.remote(num_cpus=1)(_Shard)
        return actor.remote(self.config, self.env_config, first, n, self.policy_net.constructor_args(),
                            self.value_net.constructor_args(), self.noise)

    def reset(self, seed: int) -> None:
        self.seed = seed
        self.ray.get([a.reset.remote(seed + first) for a, (first, _) in zip(self.actors, self.shards)])

    def save_state(self) -> tuple[dict, torch.Tensor]:
        states = self.ray.get([a.save_state.remote() for a in self.actors])
        return {"workers": [env for env, _ in states]}, torch.cat([obs for _, obs in states])

    def restore_state(self, env_state: dict, obs: torch.Tensor) -> None:
        saved = env_state.get("workers") if isinstance(env_state, dict) else None
        if saved is None or len(saved) != len(self.actors):
            raise ValueError(f"the training state was saved with {len(saved) if saved else 'no'} workers, not "
                             f"{len(self.actors)}: resume it with the same --workers")
        self.ray.get([a.restore_state.remote(s, obs[first:first + n])
                      for a, s, (first, n) in zip(self.actors, saved, self.shards)])

    def collect(self, num_steps: int, generator: torch.Generator, iteration: int = 0) -> Rollout:
        weights = self.ray.put((self.policy_net.state_dict(), self.value_net.state_dict()))
        one = len(self.actors) == 1
        states = [generator.get_state() if one else
                  torch.Generator().manual_seed(_shard_seed(self.seed, iteration, k)).get_state()
                  for k in range(len(self.actors))]
        refs = [a.collect.remote(weights, num_steps, s) for a, s in zip(self.actors, states)]
        parts = []
        for k, ref in enumerate(refs):
            try:
                roll, state = self.ray.get(ref)
            except self.ray.exceptions.RayActorError:
                roll, state = self._restart(k, weights, num_steps, states[k], iteration)
            parts.append(roll)
            if one:
                generator.set_state(state)
        return Rollout.concat(parts)

    def _restart(self, k: int, weights, num_steps: int, state, iteration: int):
        """Worker k died: a new actor, its shard reset from (seed, update, k), its rollout collected again."""
        self.restarts += 1
        first, n = self.shards[k]
        warnings.warn(f"rollout worker {k} (envs {first}..{first + n - 1}) died at update {iteration}; restarted "
                      f"with its envs reset from seed {self.seed}, update {iteration}: the run differs from an "
                      f"uninterrupted one from here on", RuntimeWarning, stacklevel=3)
        self.actors[k] = self._start(k)
        self.ray.get(self.actors[k].reset.remote(_shard_seed(self.seed, iteration, k) % 2**31))
        return self.ray.get(self.actors[k].collect.remote(weights, num_steps, state))

    def close(self) -> None:
        for actor in self.actors:
            self.ray.kill(actor)


__all__ = ["RolloutPool"]
