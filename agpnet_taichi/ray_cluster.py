"""Joining a Ray cluster, shared by the layers that run on one (``distributed``: evaluation and the reproduce
commands; ``policies.workers``: PPO's rollout workers): the address, the optional import, the threads.

Ray is an optional extra (``pip install -c constraints.txt -e ".[distributed]"``), imported here lazily: without
it every command works as before, and ``--ray`` says how to install it. This module imports nothing of the project.
"""

from __future__ import annotations

import os
import re
import socket

INSTALL_HINT = 'pip install -c constraints.txt -e ".[distributed]"'
ADDRESS = re.compile(r"(ray://)?[A-Za-z0-9_.-]+:[0-9]{1,5}")
"""A running cluster's address, as ``ray start --head`` prints it (HOST:PORT), or Ray Client's ray://HOST:PORT."""
CONNECT_TIMEOUT_S = 10.0
"""How long ``connect`` waits for a cluster's port to answer."""


def require_ray():
    """The ray module, or a RuntimeError that says how to install it."""
    try:
        import ray  # the optional extra: imported only when asked for, to say how to install it if missing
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


def set_threads(threads: int) -> None:
    """Bound Taichi's (``kernels.runtime.init`` reads AGPNET_CPU_THREADS at its first simulator) and torch's CPU
    threads in this process, so that workers sharing a machine do not oversubscribe it."""
    import torch  # lazy: a shard of the SnP or random policy needs no torch until it loads a network

    os.environ["AGPNET_CPU_THREADS"] = str(threads)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)


def use_task_cpus() -> None:
    """Inside a Ray task or actor: as many Taichi and torch threads as the CPUs Ray gave it (``set_threads``)."""
    import ray  # the optional extra, here inside a Ray task, where it is installed

    set_threads(max(1, int(ray.get_runtime_context().get_assigned_resources().get("CPU", 1))))


def shards(total: int, count: int) -> list[tuple[int, int]]:
    """(first, size) of ``count`` contiguous shards of ``total`` items (episodes, envs), as even as they go and none
    empty (at most ``total`` shards)."""
    count = max(1, min(count, total))
    base, extra = divmod(total, count)
    out, first = [], 0
    for i in range(count):
        n = base + (i < extra)
        out.append((first, n))
        first += n
    return out


__all__ = ["ADDRESS", "CONNECT_TIMEOUT_S", "INSTALL_HINT", "check_address", "connect", "require_ray", "set_threads",
           "shards", "use_task_cpus"]
