"""The launch budget (``kernels.runtime.count_launches``): a batched step and a batched reset launch as many
kernels for many envs as for one (no loop over envs), and a leg's sub-step costs a fixed number of launches."""

import numpy as np

from agpnet_taichi import SimConfig, SoilSim
from agpnet_taichi.env import EnvConfig, GradingVectorEnv
from agpnet_taichi.kernels.runtime import count_launches
from agpnet_taichi.observation import world_to_pixel

CONFIG = EnvConfig(max_actions=50)


def _push_ahead(core) -> np.ndarray:
    pose = core.believed_pose()
    f = np.column_stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])])
    targets = np.stack([pose[:, :2] + 1.0 * f, pose[:, :2]], axis=1)
    return world_to_pixel(pose, targets, core.config.observation, core.config.sim.cell_size)


def _launches(num_envs: int) -> tuple[int, int]:
    venv = GradingVectorEnv(num_envs, "init", CONFIG, arch="cpu")
    venv.reset(seed=0)
    venv.step(_push_ahead(venv.core))
    with count_launches() as step:
        venv.step(_push_ahead(venv.core))
    with count_launches() as reset:
        venv.reset(seed=7)
    return step[0], reset[0]


def test_a_batch_launches_as_many_kernels_as_one_env():
    """Same seeds, same legs in every env: B = 4 launches exactly what B = 1 does, for a step and a reset."""
    assert _launches(4) == _launches(1)


def test_a_sub_step_costs_six_launches():
    """Per sub-step: push (which takes the sub-step's rows from the leg's plan on the device), four slip_pair
    launches (eight sweeps) and spill; the leg's fixed part is the plan upload and the settle after it."""
    sim = SoilSim(SimConfig.small_dozer(shape=(64, 96)), num_envs=2, arch="cpu")
    sim.set_heights(np.full(sim.config.shape, 0.05))
    sim.drive([0.5, 1.6, 0.0], [1.5, 1.6, 0.0])                 # compiles
    counts = []
    for length in (1.0, 2.0):
        with count_launches() as n:
            sim.drive([0.5, 1.6, 0.0], [0.5 + length, 1.6, 0.0])
        counts.append(n[0])
    extra_substeps = round(1.0 / sim.config.cell_size)
    assert counts[1] - counts[0] == 6 * extra_substeps
