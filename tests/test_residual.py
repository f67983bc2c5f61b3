"""The residual reward (policies/residual.py): R(S, a) - R_SnP(S) against independent envs, the expert's peek
leaving no trace, bit-identical runs, validation."""

import dataclasses

import numpy as np
import pytest
from agpnet_taichi.policies.residual import ResidualReward, expert_rewards, peek_rewards
from agpnet_taichi.policies.snp import SnPPolicy

from agpnet_taichi import SimConfig
from agpnet_taichi.env import EnvConfig, GradingVectorEnv
from agpnet_taichi.sim.observation import ObservationConfig
from agpnet_taichi.env.scenarios import ScenarioConfig

TINY = EnvConfig(sim=SimConfig.small_dozer(shape=(64, 96)),
                 scenario=ScenarioConfig(rows=1, dump_rows=0, edge_graded_fraction=0.9),
                 observation=ObservationConfig(view=(64, 64)), max_actions=3)
"""(2, 8, 8) observations, three actions an episode (the third step truncates and autoresets)."""
B, SEED, STEPS = 3, 7, 4


def _venv(**kw):
    return GradingVectorEnv(B, "random", TINY, backend="light", **kw)


def _agent_actions(steps=STEPS):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 64, (B, 2)) for _ in range(steps)]


def _same(a, b, path="state"):
    """Exact equality of nested states (arrays bit for bit, generator states, scenarios)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _same(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        _same(dataclasses.asdict(a), dataclasses.asdict(b), path)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b), path
    else:
        assert a == b, path


def _run_residual():
    env = ResidualReward(_venv(), SnPPolicy(TINY))
    obs, _ = env.reset(seed=SEED)
    out = [obs]
    for a in _agent_actions():
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, truncated, info["env_reward"], info["expert_reward"],
                    info["expert_action"]))
    return env, out


def test_residual_against_independent_envs():
    """Step t's residual = the plain env's reward for the agent's action less that of an independent env, reset
    with the same seed, replaying the agent's first t actions and then given the expert's action."""
    _, out = _run_residual()
    expert = SnPPolicy(TINY)
    actions = _agent_actions()
    plain = _venv()
    obs, _ = plain.reset(seed=SEED)
    for t, a in enumerate(actions):
        replay = _venv()
        replay_obs, _ = replay.reset(seed=SEED)
        for earlier in actions[:t]:
            replay_obs = replay.step(earlier)[0]
        np.testing.assert_array_equal(replay_obs, obs)
        expert_action = expert.act(replay_obs)
        expert_reward = replay.step(expert_action)[1]
        obs, reward, terminated, truncated, _ = plain.step(a)
        r_obs, r_reward, r_term, r_trunc, env_reward, r_expert, r_action = out[t + 1]
        np.testing.assert_array_equal(r_action, expert_action)
        np.testing.assert_array_equal(r_expert, expert_reward)
        np.testing.assert_array_equal(env_reward, reward)
        np.testing.assert_array_equal(r_reward, reward - expert_reward)
        np.testing.assert_array_equal(r_obs, obs)
        np.testing.assert_array_equal(r_term, terminated)
        np.testing.assert_array_equal(r_trunc, truncated)
    assert any(np.any(o[1] != 0) for o in out[1:])  # the test compares something


def test_peek_leaves_no_trace():
    """After every step the wrapped env's whole state equals that of a plain env given the agent's actions."""
    env = ResidualReward(_venv(), SnPPolicy(TINY))
    plain = _venv()
    env.reset(seed=SEED)
    plain.reset(seed=SEED)
    for a in _agent_actions():
        env.step(a)
        plain.step(a)
        _same(env.env.save_state(), plain.save_state())
        np.testing.assert_array_equal(env.env.core.observe(), plain.core.observe())


def test_expert_rewards_restores_state_and_matches_acting_like_the_expert():
    venv = _venv()
    obs, _ = venv.reset(seed=SEED)
    before = venv.save_state()
    rewards = expert_rewards(venv, SnPPolicy(TINY))
    assert rewards.shape == (B,) and rewards.dtype == np.float64
    _same(venv.save_state(), before)
    np.testing.assert_array_equal(venv.step(SnPPolicy(TINY).act(obs))[1], rewards)
    # An agent that acts as the expert earns a residual of exactly 0.
    env = ResidualReward(_venv(), SnPPolicy(TINY))
    obs, _ = env.reset(seed=SEED)
    assert np.all(env.step(SnPPolicy(TINY).act(obs))[1] == 0)


def test_disabled_mode_frozen_envs():
    """DISABLED autoreset: past the episode's end the env is frozen, the peek too (residual 0), and the frozen
    flags survive the peek."""
    env = ResidualReward(_venv(autoreset_mode="disabled"), SnPPolicy(TINY))
    plain = _venv(autoreset_mode="disabled")
    env.reset(seed=SEED)
    plain.reset(seed=SEED)
    for a in _agent_actions(STEPS + 1):
        _, reward, *_ = env.step(a)
        plain.step(a)
        _same(env.env.save_state(), plain.save_state())
    assert np.all(reward == 0)  # every episode ended within three actions


def test_bit_identical_runs():
    _, first = _run_residual()
    _, second = _run_residual()
    np.testing.assert_array_equal(first[0], second[0])
    for x, y in zip(first[1:], second[1:]):
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)


def test_validation():
    with pytest.raises(ValueError, match="venv"):
        ResidualReward(object(), SnPPolicy(TINY))
    with pytest.raises(ValueError, match="expert"):
        ResidualReward(_venv(), object())
    venv = _venv()
    with pytest.raises(RuntimeError, match="reset"):
        expert_rewards(venv, SnPPolicy(TINY))
    env = ResidualReward(venv, SnPPolicy(TINY))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((B, 2), np.int64))
    env.reset(seed=SEED)
    before = env.env.save_state()
    with pytest.raises(ValueError, match="action"):
        env.step(np.full((B, 2), 64))
    with pytest.raises(ValueError, match="action"):
        peek_rewards(venv, np.zeros((B + 1, 2), np.int64))
    _same(env.env.save_state(), before)
