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


@pytest.fixture(scope="module")
def one_torch_thread():
    """Torch on one thread for a test module: small nets gain nothing from a second thread, and on a busy
    2-core machine torch's spinning threads make every op many times slower. The setting is restored after."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
