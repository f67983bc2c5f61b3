"""The six legs of an action, and the reward's telescoping sum."""

import math

import numpy as np
import pytest

from agpnet_taichi import SimConfig, SoilSim
from agpnet_taichi.env.reward import RewardConfig
from agpnet_taichi.env.six_legs import BLADE_DOWN, plan_action


def test_six_legs_follow_fig5():
    pose = np.array([[1.0, 2.0, 0.3]])
    p, s = np.array([[3.0, 4.0]]), np.array([[1.0, 3.0]])
    legs = plan_action(pose, p, s, face_yaw=np.array([0.0]))
    assert [leg.blade_down for leg in legs] == list(BLADE_DOWN) and len(legs) == 6
    for a, b in zip(legs, legs[1:]):
        assert np.array_equal(a.end, b.start)  # legs chain
    face_p = math.atan2(2.0, 2.0)
    assert legs[0].end[0] == pytest.approx([1.0, 2.0, face_p])  # turn in place
    assert legs[1].end[0] == pytest.approx([3.0, 4.0, face_p])  # push along the heading
    assert legs[2].end[0] == pytest.approx([1.0, 2.0, face_p])  # reverse to the push's start
    assert legs[3].end[0] == pytest.approx([1.0, 2.0, math.pi / 2])  # face s
    assert legs[4].end[0] == pytest.approx([1.0, 3.0, math.pi / 2])
    assert legs[5].end[0] == pytest.approx([1.0, 3.0, 0.0])  # face the piles


def test_zero_length_way_points_keep_the_heading():
    pose = np.array([[1.0, 1.0, 0.7]])
    legs = plan_action(pose, pose[:, :2], pose[:, :2], np.array([0.7]))
    for leg in legs:
        assert np.allclose(leg.start, pose) and np.allclose(leg.end, pose)


@pytest.mark.parametrize("ending", ["done", "unfinished"])
def test_rewards_of_an_episode_sum_to_the_terminal_formula(ending):
    """Done: the telescoped f terms plus l_d. Unfinished (truncated, not done): the same terms less l_u."""
    cfg = SimConfig.small_dozer(shape=(96, 96))
    sim = SoilSim(cfg, arch="cpu")
    sim.set_target(np.full(cfg.shape, 0.05))
    sim.deposit_piles([[2.4, 2.4]], np.eye(2) * 0.15, [0.8])
    rc = RewardConfig(time=0.5, height=2.0)
    first = (sim.volume_above()[0], sim.mean_height_above()[0])
    v, h = first
    total, elapsed = 0.0, 0.0
    rng = np.random.default_rng(0)
    pose = np.array([[0.3, 2.4, 0.0]])
    steps = 3
    for k in range(steps):
        p = np.array([[rng.uniform(1.5, 3.5), rng.uniform(1.5, 3.3)]])
        legs = plan_action(pose, p, np.array([[0.3, rng.uniform(1.5, 3.3)]]), np.array([0.0]))
        duration = sum(sim.drive(leg.start, leg.end, leg.blade_down).duration[0] for leg in legs)
        pose = legs[-1].end
        v1, h1 = sim.volume_above()[0], sim.mean_height_above()[0]
        last = k == steps - 1
        done, unfinished = last and ending == "done", last and ending == "unfinished"
        total += rc.step(v, v1, h, h1, duration, done=done, failed=False, unfinished=unfinished)
        v, h, elapsed = v1, h1, elapsed + duration
    assert v < first[0]  # the pushes graded something
    done, unfinished = ending == "done", ending == "unfinished"
    assert total == pytest.approx(rc.episode_return(first[0], v, first[1], h, elapsed, done, False, unfinished),
                                  rel=1e-12)
    telescoped = rc.episode_return(first[0], v, first[1], h, elapsed, False, False)  # the f terms alone
    assert rc.unfinished == RewardConfig().unfinished == 5.0  # on by default
    end = rc.done if done else -rc.unfinished
    assert total == pytest.approx(telescoped + end, rel=1e-12)


def test_bad_reward_config():
    with pytest.raises(ValueError, match="reward.time"):
        RewardConfig(time=-1.0)
    with pytest.raises(ValueError, match="reward.done_fraction"):
        RewardConfig(done_fraction=0.0)
    with pytest.raises(ValueError, match="reward.grade_tolerance"):
        RewardConfig(grade_tolerance=-0.01)
    for bad in (-1.0, float("nan"), float("inf"), "10"):
        with pytest.raises(ValueError, match=r"reward.unfinished must be a finite number >= 0"):
            RewardConfig(unfinished=bad)
