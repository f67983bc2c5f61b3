"""agpnet-taichi: a Taichi soil simulator and learning toolkit for autonomous dozer grading (after AGPNet)."""

from .config import BladeSpec, MachineSpec, SimConfig
from .sim import BACKENDS, LegResult, SoilSim

__version__ = "0.1.0"
__all__ = ["BACKENDS", "BladeSpec", "LegResult", "MachineSpec", "SimConfig", "SoilSim", "__version__"]
