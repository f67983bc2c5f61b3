"""The penalty l_u of an unfinished episode (the paper's "large negative reward" when the task is not
accomplished), at the env level: paid once, on the truncating step, by the single env and by the vector env in
every autoreset mode; never by a terminated episode (done or failed); an episode's rewards still telescope.

Every run is on the light backend; each is made twice, with l_u = 5 (the default) and l_u = 0, on the same
seeds and actions: l_u changes no dynamics, so the two runs differ by exactly l_u where it is paid, and
nowhere else."""

import dataclasses

import numpy as np
import pytest

from agpnet_taichi.env import EnvConfig, GradingEnv, GradingVectorEnv
from agpnet_taichi.policies.snp import SnPPolicy

LIGHT = dict(backend="light", arch="cpu")
SHORT = EnvConfig(max_actions=2)
"""SnP does not grade an Init site in two actions: every episode is truncated unfinished."""


def _without_penalty(config: EnvConfig) -> EnvConfig:
    return dataclasses.replace(config, reward=dataclasses.replace(config.reward, unfinished=0.0))


def _episode(config: EnvConfig, scenario: str, seed: int, actions=None):
    """One episode of SnP (or of the given actions): its first info, rewards, last info and flags."""
    env = GradingEnv(scenario, config, **LIGHT)
    policy = SnPPolicy(config)
    obs, first = env.reset(seed=seed)
    rewards, terminated, truncated, k = [], False, False, 0
    while not (terminated or truncated):
        action = policy.act(obs[None])[0] if actions is None else actions[k]
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
        k += 1
    return first, rewards, info, terminated, truncated


def test_default_penalty_is_on_and_documented_with_the_coefficients():
    rc = EnvConfig().reward
    assert rc.unfinished == 5.0 and 0 < rc.unfinished < rc.failed  # leaving the site stays the worst end


def test_a_truncated_unfinished_episode_pays_l_u_once_and_still_telescopes():
    first, rewards, last, terminated, truncated = _episode(SHORT, "init", 3)
    assert truncated and not terminated and not last["done"] and len(rewards) == SHORT.max_actions
    rc = SHORT.reward
    telescoped = rc.episode_return(first["volume"], last["volume"], first["height"], last["height"], last["time"],
                                   False, False)
    assert sum(rewards) == pytest.approx(telescoped - rc.unfinished, rel=1e-9, abs=1e-9)
    assert sum(rewards) == pytest.approx(rc.episode_return(first["volume"], last["volume"], first["height"],
                                                           last["height"], last["time"], False, False, True),
                                         rel=1e-9, abs=1e-9)
    assert last["total_reward"] == pytest.approx(sum(rewards))
    # Against l_u = 0: the same episode, every reward bit for bit, the last one exactly l_u lower.
    _, free, free_last, *_ = _episode(_without_penalty(SHORT), "init", 3)
    assert rewards[:-1] == free[:-1] and rewards[-1] == free[-1] - rc.unfinished
    assert last["total_reward"] == pytest.approx(free_last["total_reward"] - rc.unfinished, abs=1e-12)


def test_the_time_limit_truncates_with_the_penalty_too():
    config = dataclasses.replace(EnvConfig(), max_time=1.0)  # any action takes longer: truncated at the first
    _, rewards, last, terminated, truncated = _episode(config, "init", 0)
    _, free, *_ = _episode(_without_penalty(config), "init", 0)
    assert truncated and not terminated and len(rewards) == 1 and last["time"] >= 1.0
    assert rewards[0] == free[0] - config.reward.unfinished


def test_terminated_episodes_pay_no_penalty():
    # Done on the last allowed action: terminated, not truncated, so the bonus and no penalty. done_fraction 0.99
    # makes the first push enough (Edge has no dumper to wait for).
    config = EnvConfig(max_actions=1)
    config = dataclasses.replace(config, reward=dataclasses.replace(config.reward, done_fraction=0.99))
    _, rewards, last, terminated, truncated = _episode(config, "edge", 0)
    _, free, *_ = _episode(_without_penalty(config), "edge", 0)
    assert last["done"] and terminated and not truncated and rewards == free
    # Failed: an action outside the site ends the episode with l_f and without l_u, also at the limit.
    corner = np.array([0, 0])  # the view's far corner: outside the site from the start pose
    _, rewards, last, terminated, truncated = _episode(SHORT, "edge", 0, actions=[corner])
    _, free, *_ = _episode(_without_penalty(SHORT), "edge", 0, actions=[corner])
    assert last["failed"] and terminated and not truncated and rewards == free
    assert rewards[0] == pytest.approx(-SHORT.reward.failed, abs=1e-12)


@pytest.mark.parametrize("mode", ["same_step", "next_step", "disabled"])
def test_the_vector_env_pays_l_u_exactly_once_per_truncated_episode(mode):
    """SnP on B = 3 Init sites for 5 steps with a 2-action limit: SAME_STEP ends episodes at steps 2 and 4,
    NEXT_STEP at 2 and 5 (step 3 resets), DISABLED at 2 and then freezes the envs (reward 0, flags repeated):
    the rewards with l_u = 5 are those with l_u = 0 less 5 at these ends, and nowhere else; and each env's
    rewards are its single envs' (seed S + i, then its own generator on), penalty included."""
    b, seed, steps = 3, 7, 5
    runs = {}
    for config in (SHORT, _without_penalty(SHORT)):
        venv = GradingVectorEnv(b, "init", config, autoreset_mode=mode, **LIGHT)
        policy = SnPPolicy(config)
        obs, _ = venv.reset(seed=seed)
        rewards, truncs, totals = [], [], []
        for _ in range(steps):
            obs, reward, terminated, truncated, info = venv.step(policy.act(obs))
            assert not terminated.any()
            rewards.append(reward)
            truncs.append(truncated)
            totals.append(info["final_info"]["total_reward"] if mode == "same_step" and truncated.any()
                          else info["total_reward"])
        runs[config.reward.unfinished] = np.array(rewards), np.array(truncs), np.array(totals)
    l_u = SHORT.reward.unfinished
    (rewards, truncs, totals), (free, free_truncs, free_totals) = runs[l_u], runs[0.0]
    assert np.array_equal(truncs, free_truncs)
    ends = {"same_step": [1, 3], "next_step": [1, 4], "disabled": [1]}[mode]  # 0-based steps that pay
    paid = np.zeros((steps, b))
    paid[ends] = l_u
    assert np.array_equal(rewards, free - paid)
    # the episode's total_reward in its last info holds the penalty once (a sum: equal up to rounding)
    np.testing.assert_allclose(totals[ends], free_totals[ends] - l_u, rtol=0, atol=1e-12)
    if mode == "disabled":
        assert truncs[1:].all() and not rewards[2:].any()  # frozen: truncated again, but nothing paid again
        return
    if mode == "same_step":  # check against single envs too (their episodes chained by their own generators)
        singles = [GradingEnv("init", SHORT, **LIGHT) for _ in range(b)]
        policy = SnPPolicy(SHORT)
        single = np.zeros((steps, b))
        for i, env in enumerate(singles):
            o, _ = env.reset(seed=seed + i)
            for t in range(steps):
                o, r, te, tr, _ = env.step(policy.act(o[None])[0])
                single[t, i] = r
                if te or tr:
                    o, _ = env.reset()
        assert np.array_equal(single, rewards)


def test_a_bad_penalty_is_refused_before_any_env_exists():
    for bad in (-0.5, float("nan"), float("-inf"), float("inf")):
        with pytest.raises(ValueError, match=r"reward\.unfinished must be a finite number >= 0, got"):
            dataclasses.replace(EnvConfig(), reward=dataclasses.replace(EnvConfig().reward, unfinished=bad))
