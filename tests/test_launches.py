"""The launch budget (``kernels.runtime.count_launches``): a batched step and a batched reset launch as many
kernels for many envs as for one (no loop over envs), and a leg's sub-steps cost a few host calls (compute graphs
of up to 32 sub-steps on ndarrays)."""

import math

import numpy as np
import pytest
import taichi as ti

from agpnet_taichi import SimConfig, SoilSim
from agpnet_taichi.env import EnvConfig, GradingVectorEnv
from agpnet_taichi.kernels.runtime import Launches, count_launches, init
from agpnet_taichi.sim.backends.taichi_backend import TaichiBackend, power_blocks
from agpnet_taichi.sim.observation import world_to_pixel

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


@pytest.mark.parametrize("storage", ["ndarray", "fields"])
def test_a_leg_costs_one_host_call_per_block_of_sub_steps_on_ndarrays(storage, monkeypatch):
    """A leg's K sub-steps (push, which takes the sub-step's rows from the leg's plan on the device, four
    slip_pair kernels of two sweeps each, and spill) run in blocks (``power_blocks``: 41 = 32 + 8 + 1),
    each with the kernel that clears the blade's marks where the block closes the leg: one compute graph each on
    ndarrays, and one launch a kernel on fields; the leg's fixed part is the plan upload, the parcels' flight and
    the settle after it."""
    substeps = []
    drive = TaichiBackend.drive
    monkeypatch.setattr(TaichiBackend, "drive", lambda self, plan: substeps.append(plan.substeps.shape[0])
                        or drive(self, plan))
    sim = SoilSim(SimConfig.small_dozer(shape=(64, 96)), num_envs=2, arch="cpu", storage=storage)
    sim.set_heights(np.full(sim.config.shape, 0.05))
    sim.drive([0.5, 1.6, 0.0], [1.5, 1.6, 0.0])                 # compiles
    counts = []
    for length in (1.0, 2.0):
        with count_launches() as n:
            sim.drive([0.5, 1.6, 0.0], [0.5 + length, 1.6, 0.0])
        counts.append(n[0])
    short, long = substeps[1:]
    assert long - short == round(1.0 / sim.config.cell_size)
    per_leg = (lambda k: len(power_blocks(k))) if storage == "ndarray" else (lambda k: 6 * k + len(power_blocks(k)))
    assert counts[1] - counts[0] == per_leg(long) - per_leg(short)
    if storage == "ndarray":
        assert counts[1] <= 30, f"a {long}-sub-step leg took {counts[1]} host calls"


@ti.kernel
def _axpy(x: ti.types.ndarray(ti.f32, ndim=1), y: ti.types.ndarray(ti.f32, ndim=1), a: ti.f32, n: ti.i32):
    for i in range(n):
        y[i] = a * x[i] + y[i]


@pytest.mark.parametrize("graph", [True, False])
def test_a_launch_sequence_runs_its_kernels_in_order_with_their_named_arguments(graph):
    """y = 2 (3 x + y) + y... as a graph and as single launches: the same numbers, and the second run takes
    the new values (a graph binds its arguments per run)."""
    init(arch="cpu")
    x, y = ti.ndarray(ti.f32, (4,)), ti.ndarray(ti.f32, (4,))
    x.from_numpy(np.arange(4, dtype=np.float32))
    y.from_numpy(np.ones(4, np.float32))
    seq = Launches([(_axpy, ("x", "y", "a", "n")), (_axpy, ("y", "x", "b", "n"))], graph=graph)
    seq.run({"x": x, "y": y, "a": 3.0, "b": 2.0, "n": 4})           # y = 3 x + y; x = 2 y + x
    np.testing.assert_array_equal(y.to_numpy(), [1, 4, 7, 10])
    np.testing.assert_array_equal(x.to_numpy(), [2, 9, 16, 23])
    seq.run({"x": x, "y": y, "a": 0.0, "b": 1.0, "n": 2})           # y unchanged; x = y + x on 2 cells
    np.testing.assert_array_equal(x.to_numpy(), [3, 13, 16, 23])


def test_a_name_with_two_types_is_refused():
    init(arch="cpu")
    seq = Launches([(_axpy, ("x", "y", "a", "a"))], graph=True)
    with pytest.raises(ValueError, match="argument 'a' is f32 in one kernel and i32 in another"):
        seq.run({"x": ti.ndarray(ti.f32, (1,)), "y": ti.ndarray(ti.f32, (1,)), "a": 1.0})


def test_parcels_that_never_rest_run_the_whole_budget_in_launch_sequences_of_powers_of_two(monkeypatch):
    """On a plane twice as steep as the parcels' friction, a dumped load slides to the site's border and keeps
    pushing into it: its parcels never rest, so they fly the whole PARTICLE_MAX_TIME (its remainder after the
    looks, 240 - 220 = 20 launches, as 16 + 4: no sequence of an odd size) and then deposit where they are, every
    quantum kept."""
    from agpnet_taichi.sim.backends import taichi_backend

    sim = SoilSim(SimConfig.small_dozer(shape=(32, 32)), num_envs=1, arch="cpu")
    c = sim.config
    sim.set_heights(np.tile(2.0 * (np.arange(32) + 0.5) * c.cell_size, (32, 1)))
    before = sim.total_volume()
    steps = []
    run = Launches.run
    monkeypatch.setattr(Launches, "run", lambda self, values: steps.append(len(self.steps)) or run(self, values))
    added = sim.drop(1.2, 0.8, 0.0005, height=0.3)
    budget = math.ceil(taichi_backend.PARTICLE_MAX_TIME / (taichi_backend.PARTICLE_CHECK_STEPS * c.particle_dt))
    assert budget == 240
    assert steps[:12] == [4, 8, 16, 32, 32, 32, 32, 32, 32, 16, 4, 1]  # then the settle's sweeps
    np.testing.assert_allclose(sim.total_volume() - before, added, rtol=0, atol=1e-12)


def test_launch_sequences_compile_with_the_first_backend_and_never_during_a_step(monkeypatch):
    """The first backend of a process compiles every launch sequence a step uses when it is built, so that no
    step stalls on a first use; a second one, of another batch size, compiles none (the sequences are the
    process's; ``test_an_env_does_not_depend_on_its_batch`` checks the bits)."""
    from agpnet_taichi.sim.backends import taichi_backend

    monkeypatch.setattr(taichi_backend, "_SEQUENCES", {})  # as in a fresh process
    compiled = []
    compile_ = Launches._compile
    monkeypatch.setattr(Launches, "_compile", lambda self: compiled.append(self) or compile_(self))
    venv = GradingVectorEnv(2, "init", CONFIG, arch="cpu")
    built = len(compiled)
    assert built == 14  # 6 sub-step blocks, 6 particle blocks, the settle's first chunk and its later ones
    venv.reset(seed=0)
    for _ in range(3):  # pushes of 1 and 2 m, a reset, and a dump in Init
        venv.step(_push_ahead(venv.core))
    _launches(3)
    assert len(compiled) == built
