"""The sim layer: the configs (``config``), Gaussian piles (``piles``), one leg cut into blade sub-steps
(``substeps``), the ego-centric view both backends sample (``observation``), the two backends (``backends``) and the
``SoilSim`` facade (``soil_sim``) over them."""

from .config import BladeSpec, MachineSpec, SimConfig
from .soil_sim import BACKENDS, LegResult, SoilSim

__all__ = ["BACKENDS", "BladeSpec", "LegResult", "MachineSpec", "SimConfig", "SoilSim"]
