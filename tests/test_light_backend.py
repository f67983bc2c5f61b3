"""The lightweight backend's model (the paper's): exact mass, a smooth pile where a push ends, the
load-dependent speed, a batch that is B single envs bit for bit, and the vector env on it."""

import math

import numpy as np
import pytest

from agpnet_taichi import SimConfig, SoilSim
from agpnet_taichi.env import EnvConfig, GradingEnv, GradingVectorEnv
from agpnet_taichi.policies import SnPPolicy
from agpnet_taichi.sim.backends.light import PILE_AHEAD, forward_speed, pile_sigma
from agpnet_taichi.sim.piles import REACH_SIGMAS, WEIGHT_SCALE

CFG = SimConfig.small_dozer(shape=(128, 192))
"""The default env's site: 6.4 m x 9.6 m of 5 cm cells, the full-size blade (2.44 m)."""
PILES = ([[3.5, 3.2], [4.5, 2.5], [3.0, 4.0], [5.5, 3.0]], [0.3, 0.15, 0.1, 0.2])
"""(centres, volumes) of one pile per env, sigma 0.25 m."""
LEGS = [  # (start, end) per env: straight ahead, oblique, backwards across the site, a curve
    (np.array([[0.3, 3.2, 0.0], [0.3, 2.0, 0.3], [7.5, 4.0, math.pi], [1.0, 2.5, 0.0]]),
     np.array([[3.0, 3.2, 0.0], [3.3, 2.0 + 3 * math.tan(0.3), 0.3], [0.2, 4.0, math.pi], [3.5, 3.5, 0.8]])),
    (np.array([[3.0, 3.2, 0.0], [1.0, 1.0, 1.2], [0.2, 4.0, math.pi], [3.5, 3.5, 0.8]]),  # the third reverses
     np.array([[5.0, 2.5, -0.4], [2.0, 4.0, 1.2], [2.0, 4.0, math.pi], [5.5, 3.5, 0.8]])),
]


def _sim(num_envs: int, first: int = 0) -> SoilSim:
    """Piles ``first`` .. ``first + num_envs - 1`` of ``PILES``, one per env, on a 2 cm layer at the target."""
    sim = SoilSim(CFG, num_envs=num_envs, backend="light")
    sim.set_heights(np.full(CFG.shape, 0.02))
    sim.set_target(np.full(CFG.shape, 0.02))
    centres, volumes = (np.asarray(a)[first: first + num_envs] for a in PILES)
    sim.deposit_piles(centres, np.eye(2) * 0.25**2, volumes, envs=np.arange(num_envs))
    return sim


def test_mass_is_conserved_exactly_over_legs():
    sim = _sim(4)
    total, moved = sim.total_quanta(), np.zeros(4)
    for start, end in LEGS:
        for blade_down in (True, False):
            result = sim.drive(start, end, blade_down)
            assert np.array_equal(sim.total_quanta(), total)
            assert np.all(result.moved_volume >= 0) and np.all(result.spilled_volume == 0)
            moved += result.moved_volume
    assert np.all(moved > 0)  # the blade moved soil in every env


def test_a_push_leaves_a_smooth_gaussian_pile_ahead_of_the_blade():
    """A pile inside the blade's lane, pushed on flat ground at the target: all of it rides ahead and is left as
    one Gaussian pile of sigma ``pile_sigma``. The sampled Gaussian's steps between cells are at most its
    steepest slope, tan(repose) (mean value theorem; sigma >= a cell, so the samples sum to its volume); the
    exact quantization adds at most the 12-bit rounding of the weights (half a weight in ``WEIGHT_SCALE`` of the
    peak, in each of two cells) and one quantum in each of two cells, and the cut at 3.5 sigma scales all
    heights by 1 / (1 - exp(-3.5^2 / 2)). So tan(max slope) <= tan(repose) (1 + exp(-3.5^2 / 2) + 1.1 peak /
    (W dx tan(repose))) + 2 quantum / dx."""
    sim = _sim(1)
    volume = sim.volume_above()[0]
    sim.drive([0.3, 3.2, 0.0], [2.5, 3.2, 0.0])
    h = sim.heights()[0] - 0.02
    assert np.all(h >= -1e-12)  # nothing was cut below the target
    assert h.sum() * CFG.cell_size**2 == pytest.approx(volume, abs=CFG.quantum_volume)
    sigma = float(pile_sigma(CFG, volume))
    assert sigma > 5 * CFG.cell_size  # a real pile, not a one-cell ridge
    tan_repose = math.tan(CFG.repose_angle)
    peak = volume / (2 * math.pi * sigma**2)
    bound = tan_repose * (1 + math.exp(-REACH_SIGMAS**2 / 2) + 1.1 * peak / (WEIGHT_SCALE * CFG.cell_size
                                                                              * tan_repose)) \
        + 2 * CFG.quantum / CFG.cell_size
    slope = math.tan(math.radians(sim.max_slope()[0]))
    assert 0.9 * tan_repose < slope <= bound
    assert h.max() == pytest.approx(peak, rel=0.02)
    # Its centre lies PILE_AHEAD sigmas ahead of the final cutting edge, on the push's line.
    ys, xs = (np.mgrid[: CFG.shape[0], : CFG.shape[1]] + 0.5) * CFG.cell_size
    centre = (xs * h).sum() / h.sum(), (ys * h).sum() / h.sum()
    edge = 2.5 + CFG.machine.blade_offset
    assert centre == pytest.approx((edge + PILE_AHEAD * sigma, 3.2), abs=0.5 * CFG.cell_size)


def test_graded_time_is_the_load_dependent_formula_on_a_hand_built_case():
    """A 0.3 m layer over x in [2.5, 4.5) m: the blade's edge runs from x = 2 m to 5 m in 60 sub-steps of a
    cell, sub-step k sweeping column 39 + k, 48 rows of the lane (|y - 3.2| <= 1.22 m). After sub-step k the
    blade carries 48 cells' layer for each layer column swept; speed and time follow the Taichi formula."""
    sim = SoilSim(CFG, backend="light")
    dx, depth = CFG.cell_size, 0.3
    layer = np.zeros(CFG.shape)
    layer[:, 50:90] = depth
    sim.set_heights(layer)
    m = CFG.machine
    result = sim.drive([2.0 - m.blade_offset, 3.2, 0.0], [5.0 - m.blade_offset, 3.2, 0.0])
    expected, advance = 0.0, float(np.float32(dx))  # the sub-step table is float32
    for k in range(1, 61):
        columns = min(max(39 + k - 49, 0), 40)
        load = 48 * columns * depth * dx**2
        share = min(1.0, load / m.blade.j1265_capacity)
        expected += advance / (m.forward_speed - (m.forward_speed - m.loaded_speed) * share)
    assert result.duration[0] == pytest.approx(expected, rel=1e-12)
    assert result.duration[0] > 3.0 / m.forward_speed + 1.0  # slower than empty: the load reached capacity
    assert 48 * 40 * depth * dx**2 > m.blade.j1265_capacity
    assert forward_speed(CFG, [0.0, 2 * m.blade.j1265_capacity]) == pytest.approx([m.forward_speed,
                                                                                    m.loaded_speed])
    # The lane is graded behind the pile's reach (its centre 2 sigma ahead of the edge at x = 5 m, 3.5 sigma
    # wide); the layer's soil is all in the pile.
    reach = (PILE_AHEAD - REACH_SIGMAS) * float(pile_sigma(CFG, 48 * 40 * depth * dx**2)) + 5.0
    after = sim.heights()[0]
    assert np.all(after[40:88, 40: int(reach / dx)] == 0)
    assert after.sum() == pytest.approx(layer.sum(), abs=CFG.quantum)


def test_a_batch_is_b_single_envs_bit_for_bit():
    batch = _sim(4)
    singles = [_sim(1, b) for b in range(4)]
    for start, end in LEGS:
        got = batch.drive(start, end)
        for b, single in enumerate(singles):
            one = single.drive(start[b], end[b])
            assert np.array_equal(single.heights()[0], batch.heights()[b])
            assert one.duration[0] == got.duration[b] and one.moved_volume[0] == got.moved_volume[b]


def test_a_push_into_the_border_leaves_its_pile_inside_the_site():
    sim = _sim(1)
    total = sim.total_quanta()
    sim.drive([0.3, 3.2, 0.0], [CFG.extent[0] - 0.1, 3.2, 0.0])
    assert np.array_equal(sim.total_quanta(), total)
    assert sim.max_slope()[0] < 40


def test_vector_light_env_runs_and_env_i_is_the_single_env():
    config = EnvConfig(max_actions=4)  # no autoreset within the three steps
    venv = GradingVectorEnv(3, "continuous", config, backend="light")
    obs, _ = venv.reset(seed=10)
    snp = SnPPolicy(config)
    for _ in range(3):
        obs, reward, terminated, truncated, infos = venv.step(snp.act(obs))
    assert obs.shape == (3, *config.observation.shape) and np.all(np.isfinite(obs))
    single = GradingEnv("continuous", config, backend="light")
    o, _ = single.reset(seed=11)
    for _ in range(3):
        o, r, *_ = single.step(snp.act(o[None])[0])
    assert np.array_equal(o, obs[1]) and r == reward[1]
    assert np.array_equal(single.core.sim.heights()[0], venv.core.sim.heights()[1])
