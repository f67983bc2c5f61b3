"""agpnet-taichi: a Taichi soil simulator and learning toolkit for autonomous dozer grading (after AGPNet)."""

import gymnasium

from .sim import BACKENDS, BladeSpec, LegResult, MachineSpec, SimConfig, SoilSim

__version__ = "0.1.0"

_ENV_NAMES = ("EnvConfig", "GradingEnv", "GradingVectorEnv")


def _register() -> None:
    """``gymnasium.make("agpnet/Grading-v0", scenario=...)`` after ``import agpnet_taichi``."""
    if "agpnet/Grading-v0" not in gymnasium.registry:
        gymnasium.register("agpnet/Grading-v0", entry_point="agpnet_taichi.env:GradingEnv")


def __getattr__(name: str):
    """The environments load on first use, so that ``import agpnet_taichi`` stays light."""
    if name in _ENV_NAMES:
        from . import env  # on first use, not at the top: the package's import stays light

        return getattr(env, name)
    raise AttributeError(f"module 'agpnet_taichi' has no attribute {name!r}")


_register()

__all__ = ["BACKENDS", "BladeSpec", "EnvConfig", "GradingEnv", "GradingVectorEnv", "LegResult", "MachineSpec",
           "SimConfig", "SoilSim", "__version__"]
