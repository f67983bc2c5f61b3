"""The facade's contract: shapes and units, exact piles, both backends, architectures, and bad input."""

import math
import os

import numpy as np
import pytest
from agpnet_taichi.kernels import runtime

from agpnet_taichi import BladeSpec, MachineSpec, SimConfig, SoilSim
from agpnet_taichi.sim.backends.light import PILE_AHEAD, pile_sigma
from agpnet_taichi.sim.piles import REACH_SIGMAS

from .conftest import small_config

CFG = small_config()


@pytest.fixture(params=["taichi", "light"])
def sim(request):
    s = SoilSim(CFG, num_envs=2, backend=request.param, arch="cpu")
    s.set_heights(np.full(CFG.shape, 0.01))
    s.deposit_piles([[0.3, 0.3]], np.eye(2) * 0.004, [2e-3])
    return s


def test_heights_round_trip_exactly(sim):
    h = sim.heights()
    assert h.shape == (2, *CFG.shape) and h.dtype == np.float64
    sim.set_heights(h)
    assert np.array_equal(sim.heights(), h)
    one = np.linspace(0, 0.05, CFG.shape[0] * CFG.shape[1]).reshape(CFG.shape)
    sim.set_heights(one)
    assert np.allclose(sim.heights(), one, atol=CFG.quantum / 2)
    assert np.array_equal(sim.heights()[0], sim.heights()[1])


def test_set_heights_and_target_of_some_envs_keep_the_others(sim):
    h, t = sim.heights(), sim.target()
    grid = np.linspace(0, 0.05, CFG.shape[0] * CFG.shape[1]).reshape(CFG.shape)
    sim.set_heights(grid[None], envs=[1])
    sim.set_target(np.full(CFG.shape, 0.02), envs=[1])
    assert np.array_equal(sim.heights()[0], h[0]) and np.array_equal(sim.target()[0], t[0])
    assert np.allclose(sim.heights()[1], grid, atol=CFG.quantum / 2) and np.all(sim.target()[1] == 0.02)
    sim.set_heights(np.stack([h[0], h[1]]), envs=[1, 0])        # in the caller's order
    assert np.array_equal(sim.heights(), h[::-1])


def test_pile_volume_is_exact_and_per_env(sim):
    sim.set_heights(np.zeros(CFG.shape))
    added = sim.deposit_piles([[0.2, 0.2], [0.4, 0.4]], [np.eye(2) * 0.002, [[0.003, 0.001], [0.001, 0.002]]],
                              [1e-3, 3e-3], envs=[0, 1])
    q = CFG.quantum_volume
    assert np.array_equal(np.rint(added / q), [round(1e-3 / q), round(3e-3 / q)])
    assert np.array_equal(sim.total_quanta(), [round(1e-3 / q), round(3e-3 / q)])
    h = sim.heights()
    # The pile's centre of mass sits at its centre, to within a cell.
    ys, xs = np.mgrid[: CFG.shape[0], : CFG.shape[1]]
    cx = ((xs + 0.5) * CFG.cell_size * h[0]).sum() / h[0].sum()
    cy = ((ys + 0.5) * CFG.cell_size * h[0]).sum() / h[0].sum()
    assert (cx, cy) == pytest.approx((0.2, 0.2), abs=CFG.cell_size)


def test_measurements(sim):
    target = np.full(CFG.shape, 0.01)
    above = sim.volume_above(target)
    assert above == pytest.approx([2e-3, 2e-3], rel=1e-3)
    assert np.all(sim.mean_height_above(target) > 0)
    assert sim.total_volume() == pytest.approx(0.01 * 0.6 * 0.6 + 2e-3, rel=1e-6)
    assert np.all((sim.max_slope() > 0) & (sim.max_slope() < 90))
    sim.set_target(target)
    assert np.array_equal(sim.volume_above(), above)


def test_leg_moves_soil_above_target_only(sim):
    sim.set_target(np.full(CFG.shape, 0.01))
    before = sim.heights()
    result = sim.drive([0.02, 0.3, 0.0], [0.3, 0.3, 0.0])
    after = sim.heights()
    assert np.all(result.moved_volume > 0) and np.all(result.duration > 0)
    assert np.all(after >= 0.01 - 1e-12)  # the blade never cuts below the target
    m, dx = CFG.machine, CFG.cell_size
    rows = slice(int((0.3 - m.blade.width / 2) / dx) + 2, int((0.3 + m.blade.width / 2) / dx) - 1)
    swept = slice(int((0.02 + m.blade_offset) / dx) + 1, int((0.3 + m.blade_offset) / dx) - 3)
    graded = after[:, rows, swept]
    if sim.backend == "light":
        # The paper's model: everything above target rides ahead, left as a Gaussian pile PILE_AHEAD sigma ahead
        # of the blade's edge, as far inside the site, that reaches 3.5 sigma (sigma at most the whole pile's).
        sigma = pile_sigma(CFG, 2e-3)
        centre = min(0.3 + m.blade_offset + PILE_AHEAD * sigma, CFG.extent[0] - PILE_AHEAD * sigma)
        assert np.all(graded[..., : int((centre - REACH_SIGMAS * sigma) / dx) - swept.start] == 0.01)
    else:
        assert np.median(graded) == 0.01  # a little spill may land behind the blade
    ahead = after[:, rows, int((0.3 + m.blade_offset) / dx):]
    assert np.all(ahead.sum(axis=(1, 2)) > before[:, rows, int((0.3 + m.blade_offset) / dx):].sum(axis=(1, 2)))
    assert np.array_equal(sim.total_quanta(), np.rint(before.sum(axis=(1, 2)) / CFG.quantum).astype(np.int64))


def test_turn_and_reverse_take_machine_time(sim):
    m = CFG.machine
    before = sim.heights()
    turn = sim.drive([0.3, 0.3, 0.0], [0.3, 0.3, math.pi / 2])
    assert turn.duration == pytest.approx(math.pi / 2 / m.turn_rate)
    back = sim.drive([0.3, 0.3, 0.0], [0.1, 0.3, 0.0])
    assert back.duration == pytest.approx(0.2 / m.reverse_speed)
    up = sim.drive([0.1, 0.3, 0.0], [0.4, 0.3, 0.0], blade_down=False)
    assert up.duration == pytest.approx(0.3 / m.forward_speed)
    assert np.array_equal(sim.heights(), before)


def test_both_backends_slow_with_load():
    m = CFG.machine
    for backend in ("taichi", "light"):
        s = SoilSim(CFG, backend=backend, arch="cpu")
        s.set_heights(np.full(CFG.shape, 0.02))
        duration = s.drive([0.05, 0.3, 0.0], [0.5, 0.3, 0.0]).duration[0]
        assert 0.45 / m.forward_speed < duration < 0.45 / m.loaded_speed


def test_state_round_trip(sim):
    state = sim.get_state()
    sim.drive([0.05, 0.3, 0.0], [0.45, 0.3, 0.0])
    sim.set_state(state)
    assert np.array_equal(sim.heights(), state["heights"] * CFG.quantum)


def test_presets():
    full, proto = MachineSpec.small_dozer(), MachineSpec.prototype()
    assert proto.blade.width == pytest.approx(full.blade.width / 9)
    assert proto.forward_speed == pytest.approx(full.forward_speed / 3)
    assert BladeSpec(2.0, 1.0).j1265_capacity == pytest.approx(1.6)
    assert SimConfig.prototype().machine == proto


def test_arch_selection():
    assert runtime.resolve_arch("cpu") == "cpu"
    assert runtime.resolve_arch("auto") in ("cpu", "cuda", "vulkan", "metal")
    with pytest.raises(ValueError, match="arch"):
        runtime.resolve_arch("gpu")
    assert SoilSim(CFG, arch="cpu").arch == runtime.current_arch()
    assert SoilSim(CFG, backend="light").arch == "numpy"


def test_loops_run_serially_on_one_cpu_thread_only():
    assert runtime.serial_loops("cpu", 1)
    assert not runtime.serial_loops("cpu", 2)
    assert not runtime.serial_loops("cuda", 1)  # a serial loop on a GPU would run on one of its threads
    assert runtime.serial_loops("cpu", None) == (os.cpu_count() == 1)
    SoilSim(CFG, arch="cpu")  # Taichi is initialized; the flag the kernels read follows the rule
    assert runtime.serial == runtime.serial_loops(runtime.current_arch(), runtime._state["threads"])


# ---- bad input: a clear ValueError naming the parameter, and the state unchanged ----------------------
@pytest.mark.parametrize("kwargs, name", [
    (dict(cell_size=0.0), "cell_size"), (dict(cell_size=-1.0), "cell_size"),
    (dict(repose_angle_deg=0.0), "repose_angle_deg"), (dict(repose_angle_deg=90.0), "repose_angle_deg"),
    (dict(shape=(2, 10)), "shape"), (dict(quantum=float("nan")), "quantum"),
])
def test_bad_config(kwargs, name):
    with pytest.raises(ValueError, match=name):
        SimConfig(**kwargs)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="arch"):
        SoilSim(CFG, arch="tpu")
    with pytest.raises(ValueError, match="backend"):
        SoilSim(CFG, backend="gpu")
    with pytest.raises(ValueError, match="num_envs"):
        SoilSim(CFG, num_envs=0)


@pytest.mark.parametrize("call, name", [
    (lambda s: s.set_heights(np.full(CFG.shape, np.nan)), "heights"),
    (lambda s: s.set_heights(np.full(CFG.shape, np.inf)), "heights"),
    (lambda s: s.set_heights(np.zeros((5, 5))), "heights"),
    (lambda s: s.set_target(np.zeros((3, *CFG.shape))), "target"),
    (lambda s: s.set_heights(np.zeros((2, *CFG.shape)), envs=[1]), "heights"),
    (lambda s: s.set_heights(np.zeros(CFG.shape), envs=[1, 1]), "envs"),
    (lambda s: s.set_target(np.zeros(CFG.shape), envs=[2]), "envs"),
    (lambda s: s.drive([-1.0, 0.3, 0.0], [0.3, 0.3, 0.0]), "start"),
    (lambda s: s.drive([0.1, 0.3, 0.0], [0.3, 9.0, 0.0]), "end"),
    (lambda s: s.drive([0.1, 0.3, np.nan], [0.3, 0.3, 0.0]), "start"),
    (lambda s: s.deposit_piles([[0.3, 0.3]], np.eye(2) * -1.0, [1e-3]), "covariances"),
    (lambda s: s.deposit_piles([[3.0, 0.3]], np.eye(2) * 0.01, [1e-3]), "centers"),
    (lambda s: s.deposit_piles([[0.3, 0.3]], np.eye(2) * 0.01, [-1.0]), "volumes"),
    (lambda s: s.drop(0.3, 0.3, volume=0.0), "volume"),
    (lambda s: s.drop(0.3, 7.0, volume=1e-3), "drop point"),
    (lambda s: s.settle(max_sweeps=-1), "max_sweeps"),
])
def test_bad_input_leaves_state_unchanged(sim, call, name):
    before = sim.get_state()
    with pytest.raises(ValueError, match=name):
        call(sim)
    after = sim.get_state()
    assert before.keys() == after.keys()
    for key in before:
        assert np.array_equal(before[key], after[key]), key


def test_settle_one_env_leaves_the_others_alone():
    s = SoilSim(CFG, num_envs=2, arch="cpu")
    h = np.zeros((2, *CFG.shape))
    h[:, 28:32, 28:32] = 0.2  # a column in both
    s.set_heights(h)
    assert s.settle(max_sweeps=2000, envs=[1]) > 0
    after = s.heights()
    assert np.array_equal(after[0], h[0]) and not np.array_equal(after[1], h[1])
    with pytest.raises(ValueError, match="envs"):
        s.settle(envs=[2])
