"""Scenarios: seeded, each one's defining property (paper Fig. 2), piles and pose in the site, exact volumes in
the simulator (piles and the dumper, both backends), and bad input."""

import numpy as np
import pytest

from agpnet_taichi import SimConfig, SoilSim
from agpnet_taichi.env.scenarios import (
    SCENARIOS,
    Dump,
    ScenarioConfig,
    apply_dump,
    apply_scenario,
    apply_scenarios,
    make_scenario,
    pose_fits,
    scenario_names,
)

SITE = SimConfig.small_dozer(shape=(128, 128))
CFG = ScenarioConfig()
H_DES = round(CFG.target_height / SITE.quantum) * SITE.quantum


def make(name, seed=0, site=SITE, cfg=CFG):
    return make_scenario(name, site, cfg, np.random.default_rng(seed))


def cell(site, x, y):
    return int(y / site.cell_size), int(x / site.cell_size)


@pytest.fixture(scope="module")
def taichi_sim():
    return SoilSim(SITE, num_envs=1, backend="taichi", arch="cpu")


def arrays(s):
    return [s.base, s.target, s.centers, s.covariances, s.volumes, s.pose, s.graded]


@pytest.mark.parametrize("name", SCENARIOS)
def test_same_seed_same_scenario_other_seed_other(name):
    a, b, c = make(name, 7), make(name, 7), make(name, 8)
    assert all(np.array_equal(x, y) for x, y in zip(arrays(a), arrays(b)))
    assert a.dumps == b.dumps
    assert a.name == name
    assert not (a.centers.shape == c.centers.shape and np.array_equal(a.centers, c.centers))
    with pytest.raises(ValueError):  # read-only: a scenario cannot be changed by accident
        a.base[0, 0] = 1.0


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.parametrize("seed", range(5))
def test_piles_in_the_site_and_the_dozer_fits_facing_them(name, seed):
    s = make(name, seed)
    width, height = SITE.extent
    n = len(s.volumes)
    assert n >= 1 and s.centers.shape == (n, 2) and s.covariances.shape == (n, 2, 2)
    assert np.all((s.centers >= 0) & (s.centers <= [width, height]))
    assert np.all(np.linalg.eigvalsh(s.covariances) > 0)
    assert np.allclose(s.covariances, s.covariances.transpose(0, 2, 1))
    assert np.all(s.volumes > 0)
    assert s.pose.shape == (3,) and s.pose[2] == 0.0 and pose_fits(SITE, s.pose)
    blade_x = s.pose[0] + SITE.machine.blade_offset
    piles = s.volumes >= CFG.volume_range[0]  # the lattice / random piles (Edge's leftovers are smaller)
    assert np.all(s.centers[piles, 0] >= blade_x + CFG.front_gap - CFG.jitter - 1e-9)  # ahead of the dozer
    for d in s.dumps:
        assert 0 <= d.x <= width and 0 <= d.y <= height and d.x > blade_x
    assert s.base.shape == s.target.shape == s.graded.shape == SITE.shape and s.graded.dtype == bool


def test_init_has_no_graded_area_and_the_dumper_adds_rows_beyond():
    for seed in range(3):
        s = make("init", seed)
        assert not s.graded.any()
        assert np.all(s.base == 0.0)
        build = s.target > s.base
        assert build.any() and np.all(s.target[build] == H_DES) and not np.any(s.base[build] == H_DES)
        assert len(s.dumps) == CFG.dump_rows * CFG.cols
        assert min(d.x for d in s.dumps) > s.centers[:, 0].max()
        assert sorted(d.after_action for d in s.dumps) == [CFG.dump_every * (k + 1) for k in range(CFG.dump_rows)
                                                            for _ in range(CFG.cols)]
        assert s.dump_volume == pytest.approx(CFG.dump_rows * CFG.cols * CFG.dump_volume)
        assert len(s.volumes) == CFG.rows * CFG.cols


def test_continuous_dozer_on_the_platform_at_h_des(taichi_sim):
    s = make("continuous", 1)
    i, j = cell(SITE, s.pose[0], s.pose[1])
    assert s.base[i, j] == s.target[i, j] == H_DES and s.graded[i, j]
    assert s.graded[:, : j + 1].all()  # under and behind the dozer
    # The first row is dumped on the platform, at its edge; the dumper adds rows beyond.
    first = s.centers[s.centers[:, 0] < s.centers[:, 0].min() + CFG.row_spacing / 2]
    assert all(s.graded[cell(SITE, x, y)] for x, y in first)
    assert not s.graded[:, -1].any() and np.all(s.target == H_DES)
    assert len(s.dumps) == CFG.dump_rows * CFG.cols and min(d.x for d in s.dumps) > s.centers[:, 0].max()
    apply_scenario(taichi_sim, s)
    assert taichi_sim.heights()[0, i, j] == pytest.approx(H_DES, abs=SITE.quantum / 2)


def test_edge_mostly_graded_final_row_and_leftovers_no_dumper():
    for seed in range(3):
        s = make("edge", seed)
        assert s.graded.mean() > 0.5
        assert s.dumps == ()
        i, j = cell(SITE, s.pose[0], s.pose[1])
        assert s.graded[i, j]
        piles = s.volumes >= CFG.volume_range[0]
        assert piles.sum() == CFG.cols  # the final row
        edge = CFG.edge_graded_fraction * SITE.extent[0]
        assert np.all(np.abs(s.centers[piles, 0] - edge) <= CFG.jitter + 1e-9)
        leftovers = s.centers[~piles]
        assert CFG.edge_leftovers[0] <= len(leftovers) <= CFG.edge_leftovers[1]
        assert all(s.graded[cell(SITE, x, y)] for x, y in leftovers)


def test_random_varies_counts_and_platforms():
    scenarios = [make("random", seed) for seed in range(30)]
    counts = {len(s.volumes) for s in scenarios}
    assert len(counts) > 3 and min(counts) >= CFG.random_piles[0] and max(counts) <= CFG.random_piles[1]
    platforms = [s.graded.any() for s in scenarios]
    assert any(platforms) and not all(platforms)
    assert len({float(s.pose[1]) for s in scenarios}) > 1
    assert all(s.dumps == () for s in scenarios)


def test_prototype_scenarios_fit_the_sandbox():
    site = SimConfig.prototype()
    cfg = ScenarioConfig.prototype()
    for name in SCENARIOS:
        s = make(name, 3, site, cfg)
        assert pose_fits(site, s.pose) and s.base.shape == site.shape
    assert make("edge", 3, site, cfg).graded.mean() > 0.5


@pytest.mark.parametrize("backend", ["taichi", "light"])
@pytest.mark.parametrize("name", SCENARIOS)
def test_apply_scenario_volume_is_base_plus_piles(name, backend, taichi_sim):
    sim = taichi_sim if backend == "taichi" else SoilSim(SITE, num_envs=1, backend="light")
    s = make(name, 2)
    added = apply_scenario(sim, s)
    qv = SITE.quantum_volume
    piles_q = np.rint(s.volumes / qv).sum()
    base_q = np.rint(s.base / SITE.quantum).sum()
    assert abs(int(sim.total_quanta()[0]) - (base_q + piles_q)) <= len(s.volumes)
    assert added[0] == pytest.approx(piles_q * qv, abs=len(s.volumes) * qv)
    assert np.array_equal(sim.target()[0], s.target)
    if backend == "taichi":  # settled: no slope steeper than repose (and a little for the diagonal quanta)
        assert sim.max_slope()[0] <= SITE.repose_angle_deg + 0.5


def test_apply_scenario_to_one_env_keeps_the_others():
    sim = SoilSim(SITE, num_envs=2, backend="light")
    init, edge = make("init", 4), make("edge", 4)
    apply_scenario(sim, init)
    before = sim.heights()[0].copy()
    apply_scenario(sim, edge, env=1)
    h, t = sim.heights(), sim.target()
    assert np.array_equal(h[0], before) and np.array_equal(t[0], init.target)
    one = SoilSim(SITE, num_envs=1, backend="light")
    apply_scenario(one, edge)
    assert np.array_equal(h[1], one.heights()[0]) and np.array_equal(t[1], edge.target)


def test_apply_scenarios_in_one_batch_equals_each_alone(taichi_sim):
    """Three envs reset together (envs 2 and 0 of a batch of 3, env 1 kept) end bit for bit as each alone."""
    sim = SoilSim(SITE, num_envs=3, backend="taichi", arch="cpu")
    apply_scenario(sim, make("random", 9))
    kept = sim.heights()[1].copy()
    batch = [make("init", 5), make("edge", 6)]
    added = apply_scenarios(sim, batch, [2, 0])
    h, t = sim.heights(), sim.target()
    assert np.array_equal(h[1], kept)
    for env, sc in zip([2, 0], batch):
        apply_scenario(taichi_sim, sc)
        assert np.array_equal(h[env], taichi_sim.heights()[0]) and np.array_equal(t[env], sc.target)
        assert added[env] == pytest.approx(np.rint(sc.volumes / SITE.quantum_volume).sum() * SITE.quantum_volume,
                                           abs=len(sc.volumes) * SITE.quantum_volume)
    assert added[1] == 0.0


def test_apply_scenarios_bad_input_changes_nothing():
    sim = SoilSim(SITE, num_envs=2, backend="light")
    apply_scenario(sim, make("init", 1))
    before = sim.heights()
    for scenarios, envs, match in (([make("init")] * 2, [0, 0], "envs"), ([make("init")], [0, 1], "envs"),
                                   ([], [], "scenarios"), ([make("init")], [2], "env"),
                                   (["init"], [0], "scenarios")):
        with pytest.raises(ValueError, match=match):
            apply_scenarios(sim, scenarios, envs)
    assert np.array_equal(sim.heights(), before)


@pytest.mark.parametrize("backend", ["taichi", "light"])
def test_dumper_adds_the_configured_volume_exactly(backend, taichi_sim):
    sim = taichi_sim if backend == "taichi" else SoilSim(SITE, num_envs=1, backend="light")
    s = make("init", 5)
    apply_scenario(sim, s)
    qv = SITE.quantum_volume
    for k, d in enumerate(s.dumps):
        before = int(sim.total_quanta()[0])
        added = apply_dump(sim, d, seed=k)
        want = round(d.volume / qv)
        assert int(sim.total_quanta()[0]) - before == want
        assert added[0] == pytest.approx(want * qv, abs=qv / 2)
        assert d.volume == CFG.dump_volume
    if backend == "taichi":
        assert sim.max_slope()[0] <= SITE.repose_angle_deg + 0.5


@pytest.mark.parametrize("bad", ["bogus", (), ("init", "bogus"), 3])
def test_scenario_names_refuses_bad_input(bad):
    with pytest.raises(ValueError, match="scenario must be one of .* or a non-empty sequence of them"):
        scenario_names(bad)


def test_scenario_names_takes_one_or_several():
    assert scenario_names("edge") == ("edge",)
    assert scenario_names(["init", "edge"]) == ("init", "edge")


def test_unknown_scenario_names_the_accepted_ones():
    with pytest.raises(ValueError, match="scenario must be one of") as e:
        make_scenario("bogus", SITE, CFG, np.random.default_rng(0))
    assert all(name in str(e.value) for name in SCENARIOS)


@pytest.mark.parametrize("field, value", [
    ("rows", 0), ("cols", 2.5), ("target_height", -0.1), ("volume_range", (0.3, 0.1)), ("sigma_range", (0.0, 1.0)),
    ("jitter", 0.6), ("dump_every", 0), ("dump_volume", 0.0), ("edge_graded_fraction", 0.3),
    ("edge_leftovers", (3, 1)), ("random_piles", (0, 4)), ("random_platform_prob", 1.5), ("col_spacing", -1.0),
])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ScenarioConfig(**{field: value})


@pytest.mark.parametrize("field, value", [
    ("rows", 5), ("dump_rows", 3), ("front_gap", 5.0), ("col_spacing", 3.0), ("cols", 20),
    ("edge_graded_fraction", 0.99), ("platform_ahead", 4.0), ("start_margin", 10.0),
])
def test_config_that_does_not_fit_the_site_names_the_field(field, value):
    cfg = ScenarioConfig(**{field: value})
    with pytest.raises(ValueError, match=field):
        cfg.check(SITE)
    with pytest.raises(ValueError, match=field):
        make_scenario("init", SITE, cfg, np.random.default_rng(0))


def test_bad_arguments():
    with pytest.raises(ValueError, match="rng"):
        make_scenario("init", SITE, CFG, rng="seed")
    with pytest.raises(ValueError, match="sim_config"):
        make_scenario("init", None, CFG, np.random.default_rng(0))
    sim = SoilSim(SimConfig.small_dozer(shape=(64, 64)), num_envs=1, backend="light")
    with pytest.raises(ValueError, match="scenario"):
        apply_scenario(sim, make("init"))
    sim = SoilSim(SITE, num_envs=1, backend="light")
    with pytest.raises(ValueError, match="env"):
        apply_scenario(sim, make("init"), env=1)
    with pytest.raises(ValueError, match="env"):
        apply_dump(sim, Dump(1, 1.0, 1.0, 0.1, 1.0, 0.2), env=-1)
    with pytest.raises(ValueError, match="volume"):
        apply_dump(sim, Dump(1, 1.0, 1.0, -0.1, 1.0, 0.2))
