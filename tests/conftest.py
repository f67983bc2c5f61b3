import os
from pathlib import Path

import numpy as np
import pytest

from agpnet_taichi import MachineSpec, SimConfig

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def small_config(**kw) -> SimConfig:
    """A 0.6 m x 0.6 m site for the 1:9 prototype at 1 cm cells: every physics path, in milliseconds."""
    base = dict(shape=(60, 60), cell_size=0.01, machine=MachineSpec.prototype(), particle_capacity=1024)
    base.update(kw)
    return SimConfig(**base)


@pytest.fixture
def rng():
    return np.random.default_rng(int(os.environ.get("AGPNET_TEST_SEED", "0")))
