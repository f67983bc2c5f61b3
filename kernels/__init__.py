"""Taichi kernels of the soil simulator, batched over B environments in one launch.

This package knows nothing of the layers above it. State lives in ndarrays owned by the caller
(``agpnet_taichi.backends.taichi_backend``); every kernel works on integer height quanta.
"""

from . import blade, particles, reductions, slippage
from .runtime import ARCHS, current_arch, init, resolve_arch

__all__ = ["ARCHS", "blade", "current_arch", "init", "particles", "reductions", "resolve_arch", "slippage"]
