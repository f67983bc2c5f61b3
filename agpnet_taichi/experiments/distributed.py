"""Scale-out on Ray (the optional extra: ``pip install -c constraints.txt -e ".[distributed]"``).

``run_cells`` runs the episodes of several (policy, scenario) cells as Ray tasks, each a contiguous shard of a
cell's episodes on a simulator of its own. ``Cluster.train`` runs the reproduce commands' expert datasets and
training runs as tasks scheduled by their dependencies (a dataset before the runs that read it, a warm start's
bc run before the runs it starts). An episode's result depends on its reset seed alone
(``rollout.run_episodes``: env i of a batch is a single env; a drawing policy takes the episode's own generator;
a network's logits do not depend on the batch), so the shards give the episodes of the local run bit for bit,
whatever their number. docs/distributed.md says how to start a cluster and what scales.

Ray is imported lazily (it is an optional extra; ``ray_cluster`` joins the cluster): without it every command works
as before and ``--ray`` says how to install it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ..checks import is_int
from ..progress import ProgressBar
from ..ray_cluster import check_address, connect, shards, use_task_cpus
from .rollout import recorded_episodes, run_episodes


def _shard(policy: str, scenario: str, first: int, count: int, seed: int, recorded: frozenset, options: dict):
    """Episodes first .. first + count - 1 of one cell (reset seeds seed + k), on a simulator of this worker's
    own, with as many threads as the task holds CPUs. The episodes not recorded come back without their
    observations: they are the bulk of an episode, and the table needs none of them."""
    use_task_cpus()
    keep = {k - first for k in recorded if first <= k < first + count}
    episodes = run_episodes(policy, scenario, count, seed=seed + first, record_maps=keep, **options)
    return [ep if n in keep else dataclasses.replace(ep, observations=ep.observations[:0], true_observations=None)
            for n, ep in enumerate(episodes)]


def run_cells(cells: Sequence[tuple[str, str]], episodes: int, seed: int, address: str, workers: int | None = None,
              record_maps=(), progress: bool = False, **options) -> dict:
    """``{(policy, scenario): [Episode, ...]}`` for every cell, episode k reset with seed + k, as
    ``run_episodes`` gives them, run on the Ray cluster at ``address`` (``connect``) in ``workers`` shards a cell
    (default: the cluster's CPUs), each a task of one CPU. ``options`` go to ``run_episodes`` (config, backend,
    storage, arch, num_envs, noise, sample)."""
    if workers is not None and not (isinstance(workers, int) and not isinstance(workers, bool) and workers >= 1):
        raise ValueError(f"workers must be None or an integer >= 1, got {workers!r}")
    recorded = frozenset(recorded_episodes(record_maps, episodes))
    ray = connect(address)
    workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    task = ray.remote(num_cpus=1, max_retries=3)(_shard)
    refs = {cell: [task.remote(*cell, first, count, seed, recorded, options)
                   for first, count in shards(episodes, workers)] for cell in cells}
    every = [r for rs in refs.values() for r in rs]
    _wait(ray, every, progress, f"ray: {len(every)} shards")
    return {cell: [ep for shard in ray.get(rs) for ep in shard] for cell, rs in refs.items()}


def _wait(ray, refs: list, progress: bool, description: str) -> None:
    """Wait for every task of ``refs``, advancing a progress bar; a failed task raises as soon as it fails."""
    pending = list(refs)
    with ProgressBar(progress, description, len(pending)) as advance:
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            ray.get(finished)
            advance()


def _collect(data, backend: str, storage: str, arch: str) -> str:
    """Task: an expert dataset collected where it is absent (``reproduce.ExpertData.ensure``)."""
    use_task_cpus()
    return str(data.ensure(backend, storage, arch))


def _train(run, *after) -> str:
    """Task: a training run trained or resumed (``reproduce.train_run``) once the tasks ``after`` (its dataset, its
    warm start) are done, on as many threads as it holds CPUs."""
    from .reproduce import train_run  # not at the top: a cycle (reproduce imports evaluate, which imports this)

    use_task_cpus()
    return str(train_run(run))


@dataclass(frozen=True)
class Cluster:
    """Where a reproduce command runs: the Ray cluster at ``address`` (``connect``). Evaluation cells run in
    ``workers`` shards each (``run_cells``; default the cluster's CPUs); each training run is a task of
    ``train_cpus`` CPUs, on as many torch and Taichi threads (default: this process's torch threads, what a local
    run trains on). Torch's sums depend on the thread count, so a run's checkpoint equals the local run's where
    the threads are the same; the evaluations equal it whatever the shards."""

    address: str
    workers: int | None = None
    train_cpus: int | None = None

    def __post_init__(self):
        check_address(self.address)
        for name in ("workers", "train_cpus"):
            value = getattr(self, name)
            if value is not None and not (is_int(value) and value >= 1):
                raise ValueError(f"{name} must be None or an integer >= 1, got {value!r}")

    def threads(self) -> int:
        import torch  # lazy, as in set_threads

        return self.train_cpus or torch.get_num_threads()

    def train(self, runs: Sequence, datasets: Sequence, backend: str, storage: str, arch: str,
              progress: bool = False) -> dict[str, Path]:
        """Every dataset of ``datasets`` (``reproduce.ExpertData``) collected where absent and every run of
        ``runs`` (``reproduce.Run``) trained or resumed, as Ray tasks; returns each run's checkpoint by name. A
        killed driver leaves the finished runs and datasets on disk, and a rerun resumes from them."""
        ray = connect(self.address)
        cpus = self.threads()
        largest = max((n["Resources"].get("CPU", 0) for n in ray.nodes() if n.get("Alive")), default=0)
        if cpus > largest:
            raise ValueError(f"train_cpus must be at most the CPUs of the cluster's largest machine ({int(largest)}), "
                             f"got {cpus}")
        collect = ray.remote(num_cpus=1)(_collect)
        train = ray.remote(num_cpus=cpus)(_train)
        collected = {str(d.path): collect.remote(d, backend, storage, arch) for d in datasets}
        trained: dict = {}

        def submit(run):
            key = str(run.config.out)
            if key not in trained:
                after = ([submit(run.pretrain)] if run.pretrain is not None else []) + \
                    ([collected[str(run.data.path)]] if run.data is not None else [])
                trained[key] = train.remote(run, *after)
            return trained[key]

        refs = [submit(run) for run in runs]
        _wait(ray, [*collected.values(), *trained.values()], progress, f"ray: {len(trained)} training runs")
        return {run.name: Path(ray.get(ref)) for run, ref in zip(runs, refs)}


__all__ = ["Cluster", "run_cells"]
