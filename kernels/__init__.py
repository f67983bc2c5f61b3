"""Taichi kernels of the soil simulator, batched over B environments in one launch.

This package knows nothing of the layers above it. State lives in arrays owned by the caller
(``agpnet_taichi.sim.backends.taichi_backend``); every kernel works on integer height quanta. ``kernel_set``
gives the kernels for a storage of the (B, H, W) state arrays: "ndarray" or "fields" (see ``types.GRIDS``).
"""

import functools
from types import SimpleNamespace

from . import blade, observation, particles, reductions, slippage
from .runtime import ARCHS, current_arch, init, resolve_arch
from .types import GRIDS

STORAGES = tuple(GRIDS)


@functools.cache
def kernel_set(storage: str) -> SimpleNamespace:
    """Every kernel that takes state arrays, built for ``storage``, plus those that take none."""
    if storage not in GRIDS:
        raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
    merged = {}
    for module in (slippage, blade, particles, reductions, observation):
        merged.update(vars(module.build(storage)))
    return SimpleNamespace(**merged, spawn=particles.spawn, carried=particles.carried)


__all__ = ["ARCHS", "STORAGES", "blade", "current_arch", "init", "kernel_set", "particles", "reductions",
           "resolve_arch", "slippage"]
