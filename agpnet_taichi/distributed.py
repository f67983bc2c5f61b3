"""Scale-out on Ray (the optional extra: ``pip install -c constraints.txt -e ".[distributed]"``).

``run_cells`` runs the episodes of several (policy, scenario) cells as Ray tasks, each a contiguous shard of a
cell's episodes on a simulator of its own. An episode's result depends on its reset seed alone
(``rollout.run_episodes``: env i of a batch is a single env; a drawing policy takes the episode's own generator;
a network's logits do not depend on the batch), so the shards give the episodes of the local run bit for bit,
whatever their number. docs/distributed.md says how to start a cluster and what scales.

Ray is imported here only, and lazily (it is an optional extra): without it every command works as before and
``--ray`` says how to install it.
"""

from __future__ import annotations

import dataclasses
import os
import re
import socket
from collections.abc import Sequence

from .progress import ProgressBar

INSTALL_HINT = 'pip install -c constraints.txt -e ".[distributed]"'
ADDRESS = re.compile(r"(ray://)?[A-Za-z0-9_.-]+:[0-9]{1,5}")
"""A running cluster's address, as ``ray start --head`` prints it (HOST:PORT), or Ray Client's ray://HOST:PORT."""
CONNECT_TIMEOUT_S = 10.0
"""How long ``connect`` waits for a cluster's port to answer."""


def require_ray():
    """The ray module, or a RuntimeError that says how to install it."""
    try:
        import ray
    except ImportError as err:
        raise RuntimeError(f"--ray needs Ray, an optional extra of agpnet-taichi: {INSTALL_HINT}") from err
    return ray


def check_address(address: str) -> str:
    """``address``: "auto" (a local Ray cluster sized to this machine) or a running cluster's HOST:PORT."""
    if not (isinstance(address, str) and (address == "auto" or ADDRESS.fullmatch(address))):
        raise ValueError(f"ray address must be 'auto' (a local cluster) or HOST:PORT of a running cluster (as "
                         f"'ray start --head' prints it), got {address!r}")
    return address


def connect(address: str, num_cpus: int | None = None):
    """Join the Ray cluster at ``address`` (``check_address``), starting a local one for "auto" with
    ``num_cpus`` CPUs (default: this machine's); once per process. Returns the ray module."""
    address = check_address(address)
    ray = require_ray()
    if ray.is_initialized():
        return ray
    if address == "auto":
        ray.init(num_cpus=num_cpus, include_dashboard=False, configure_logging=False, log_to_driver=False)
        return ray
    host, port = address.removeprefix("ray://").rsplit(":", 1)
    try:  # ray.init retries an address where nothing answers for minutes: knock first
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as err:
        raise RuntimeError(f"no Ray cluster answers at {address} ({err}); start one with 'ray start --head' "
                           f"(docs/distributed.md)") from err
    try:
        ray.init(address=address, configure_logging=False, log_to_driver=False)
    except (ConnectionError, TimeoutError, RuntimeError) as err:
        raise RuntimeError(f"could not join the Ray cluster at {address}: {err}") from err
    return ray


def shards(episodes: int, count: int) -> list[tuple[int, int]]:
    """(first episode, episodes) of ``count`` contiguous shards of ``episodes`` episodes, as even as they go
    (none empty: at most ``episodes`` shards)."""
    count = max(1, min(count, episodes))
    base, extra = divmod(episodes, count)
    out, first = [], 0
    for i in range(count):
        n = base + (i < extra)
        out.append((first, n))
        first += n
    return out


def set_threads(threads: int) -> None:
    """Bound Taichi's (``kernels.runtime.init`` reads AGPNET_CPU_THREADS at its first simulator) and torch's CPU
    threads in this process, so that workers sharing a machine do not oversubscribe it."""
    import torch  # lazy: a shard of the SnP or random policy needs no torch until it loads a network

    os.environ["AGPNET_CPU_THREADS"] = str(threads)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)


def _shard(policy: str, scenario: str, first: int, count: int, seed: int, recorded: frozenset, options: dict):
    """Episodes first .. first + count - 1 of one cell (reset seeds seed + k), on a simulator of this worker's
    own, with as many threads as the task holds CPUs. The episodes not recorded come back without their
    observations: they are the bulk of an episode, and the table needs none of them."""
    import ray

    from .rollout import run_episodes

    set_threads(max(1, int(ray.get_runtime_context().get_assigned_resources().get("CPU", 1))))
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
    from .rollout import recorded_episodes

    if workers is not None and not (isinstance(workers, int) and not isinstance(workers, bool) and workers >= 1):
        raise ValueError(f"workers must be None or an integer >= 1, got {workers!r}")
    recorded = frozenset(recorded_episodes(record_maps, episodes))
    ray = connect(address)
    workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    task = ray.remote(num_cpus=1, max_retries=3)(_shard)
    refs = {cell: [task.remote(*cell, first, count, seed, recorded, options)
                   for first, count in shards(episodes, workers)] for cell in cells}
    pending = [r for rs in refs.values() for r in rs]
    with ProgressBar(progress, f"ray: {len(pending)} shards", len(pending)) as advance:
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            ray.get(finished)  # a failed shard raises here, not after the others
            advance()
    return {cell: [ep for shard in ray.get(rs) for ep in shard] for cell, rs in refs.items()}


__all__ = ["INSTALL_HINT", "check_address", "connect", "require_ray", "run_cells", "set_threads", "shards"]
