"""SnP, the rule-based expert, and the baselines: detection, geometry, and grading the paper's scenarios."""

import numpy as np
import pytest

from agpnet_taichi.env import EnvConfig
from agpnet_taichi.sim.observation import ObservationConfig
from agpnet_taichi.policies import POLICIES, SnPConfig, SnPPolicy, make_policy
from agpnet_taichi.policies.snp import Geometry, detect_piles, rotate_point
from agpnet_taichi.experiments.rollout import run_episodes

CFG = EnvConfig()
EPISODES = 10


def synthetic_obs(config: EnvConfig, piles, floor: float = -0.1) -> np.ndarray:
    """An observation of flat ground ``floor`` m below the target with square piles (row, col, dH m)."""
    obs = np.zeros(config.observation.shape, np.float32)
    obs[0] = floor / config.observation.dh_range
    for r, c, dh in piles:
        obs[0, r : r + 2, c : c + 2] = dh / config.observation.dh_range
    return obs


def test_rotate_point_follows_rot90():
    size = 6
    a = np.arange(size * size).reshape(size, size)
    for k in range(4):
        b = np.rot90(a, k)
        for r, c in [(0, 0), (2, 5), (4, 1)]:
            rr, cc = rotate_point(r + 0.5, c + 0.5, k, size)
            assert b[int(rr), int(cc)] == a[r, c]
            assert rotate_point(rr, cc, -k, size) == pytest.approx((r + 0.5, c + 0.5))


def test_detect_piles_finds_each_pile_and_ignores_specks():
    g, cfg = Geometry.of(CFG), SnPConfig()
    obs = synthetic_obs(CFG, [(3, 4, 0.2), (10, 15, 0.3)])
    obs[0, 20, 2] = 0.003 / CFG.observation.dh_range  # below the threshold
    labels, n = detect_piles(obs, g, cfg)
    assert n == 2
    assert labels[3, 4] != labels[10, 15] and labels[3, 4] > 0 and labels[10, 15] > 0
    assert labels[20, 2] == 0 and (labels > 0).sum() == 8


def test_snp_pushes_a_pile_ahead_far_enough_to_fill_and_stays_in_the_site():
    policy = SnPPolicy(CFG)
    g = policy.geometry
    dr, dc = g.dozer_pixel
    pile_row = dr - 8  # 3.2 m ahead of the reference point, well past the blade
    obs = synthetic_obs(CFG, [(pile_row, dc - 1, 0.3)])
    p, s = policy.act(obs[None])[0]
    p_row, p_col = divmod(int(p), g.cols)
    assert abs(p_col - dc) <= 1  # straight ahead
    # The blade's edge (blade_ahead pixels ahead of p) ends past the pile, where the room holds its soil.
    assert p_row - g.blade_ahead < pile_row
    assert obs[1].reshape(-1)[[p, s]].max() == 0


def test_snp_config_and_policy_names_are_checked():
    with pytest.raises(ValueError, match="snp.threshold"):
        SnPConfig(threshold=0.0)
    with pytest.raises(ValueError, match="snp.fill_margin"):
        SnPConfig(fill_margin=float("nan"))
    with pytest.raises(ValueError, match="policy must be one of"):
        make_policy("expert", CFG)
    with pytest.raises(ValueError, match="square view"):
        SnPPolicy(EnvConfig(observation=ObservationConfig(view=(128, 64))))
    assert set(POLICIES) == {"snp", "random", "greedy"}


def test_random_policy_is_seeded_and_in_the_action_space():
    a, b = make_policy("random", CFG, seed=3), make_policy("random", CFG, seed=3)
    obs = np.zeros((4, *CFG.observation.shape), np.float32)
    x, y = a.act(obs), b.act(obs)
    assert np.array_equal(x, y) and x.shape == (4, 2) and x.dtype == np.int64
    assert x.min() >= 0 and x.max() < CFG.observation.pixels


@pytest.fixture(scope="module")
def rollouts():
    """EPISODES seeded episodes (seeds 0 ..) of SnP and of the random policy in each scenario, on the Taichi
    backend (fields storage, one batch of EPISODES envs)."""
    return {(policy, scenario): run_episodes(policy, scenario, EPISODES, seed=0, config=CFG, backend="taichi",
                                             storage="fields", arch="cpu", num_envs=EPISODES)
            for scenario in ("init", "continuous", "edge") for policy in ("snp", "random")}


@pytest.mark.parametrize("scenario", ["init", "continuous", "edge"])
def test_snp_completes_the_papers_scenarios(rollouts, scenario):
    episodes = rollouts["snp", scenario]
    # Over seeds 0-29 SnP finishes 0.90 of Continuous, 1.00 of Init and 0.97 of Edge (agpnet evaluate --policy snp
    # --episodes 30, fields); ten episodes at 0.9 fall to 8 one time in four, so the bar over these ten is 0.8.
    assert np.mean([e.done for e in episodes]) >= 0.8
    assert not any(e.failed for e in episodes)
    # Done means 95 % graded; over all the episodes, done or not, at least 94 % of the soil to grade is gone (0.948
    # in Continuous with the monotone slippage, where two episodes end at the action budget about 93 % graded).
    assert all(e.graded_share >= 0.95 for e in episodes if e.done)
    assert np.mean([e.graded_share for e in episodes]) >= 0.94


@pytest.mark.parametrize("scenario", ["init", "continuous", "edge"])
def test_snp_beats_random(rollouts, scenario):
    snp, rnd = rollouts["snp", scenario], rollouts["random", scenario]

    def mean(episodes, key):
        return np.mean([getattr(e, key) for e in episodes])

    assert mean(snp, "volume") < mean(rnd, "volume")
    assert mean(snp, "height") < mean(rnd, "height")
    assert mean(snp, "total_reward") > mean(rnd, "total_reward")
    assert mean(snp, "done") > mean(rnd, "done")
    # Not time: random pixels mostly leave the site within an action or two, which ends the episode at once
    # (failed), so random's episodes are the shortest. Even its soil graded per second is higher in
    # Continuous (0.0066 against SnP's 0.0046 m^3/s over seeds 0-9): it stops after the cheap first pushes.
    assert mean(rnd, "failed") == 1.0
