"""The grading MDP: Gymnasium's checker, seeded determinism, the reward's sum, and bad input."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import agpnet_taichi  # noqa: F401  (registers agpnet/Grading-v0)
from agpnet_taichi.env import EnvConfig, GradingEnv
from agpnet_taichi.env.scenarios import SCENARIOS
from agpnet_taichi.sim.observation import ObservationConfig


def small_env(scenario="random", **kw) -> GradingEnv:
    return GradingEnv(scenario=scenario, config=EnvConfig(max_actions=6), arch="cpu", **kw)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_check_env_on_every_scenario(scenario):
    env = small_env(scenario)
    check_env(env, skip_render_check=True)


def _rollout(env: GradingEnv, seed: int, steps: int = 4):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        out += [obs, np.array([reward]), info["trajectory"]]
        if terminated or truncated:
            break
    return out


def test_same_seed_same_trajectory_twice():
    a, b = _rollout(small_env("init"), 3), _rollout(small_env("init"), 3)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    c = _rollout(small_env("init"), 4)
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_rewards_sum_to_the_terminal_formula():
    env = small_env("edge")
    _, info0 = env.reset(seed=1)
    env.action_space.seed(1)
    total, terminated, truncated = 0.0, False, False
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        total += reward
    rc = env.config.reward
    done = info["done"]
    failed = terminated and not done
    expected = rc.episode_return(info0["volume"], info["volume"], info0["height"], info["height"], info["time"],
                                 done, failed)
    assert total == pytest.approx(expected, rel=1e-9, abs=1e-9)
    assert info["total_reward"] == pytest.approx(total)


def test_make_and_render():
    env = gym.make("agpnet/Grading-v0", scenario="continuous", config=EnvConfig(max_actions=3), arch="cpu",
                   render_mode="rgb_array")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0


def test_save_and_restore_state_replays_exactly():
    env = small_env("init")
    env.reset(seed=5)
    state = env.save_state()
    action = np.array([10, 20])
    first = env.step(action)
    env.restore_state(state)
    again = env.step(action)
    assert np.array_equal(first[0], again[0]) and first[1] == again[1]


def test_bad_input():
    with pytest.raises(ValueError, match="scenario"):
        GradingEnv(scenario="desert", arch="cpu")
    env = small_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([env.action_space.nvec[0], 0]))
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([-1, 0]))
    with pytest.raises(ValueError, match="max_actions"):
        EnvConfig(max_actions=0)
    with pytest.raises(ValueError, match="observation.view"):
        EnvConfig(observation=ObservationConfig(view=(256, 256)))  # the default site is 128 x 128 cells
    with pytest.raises(ValueError, match="downsample_log2"):
        ObservationConfig(downsample_log2=9)


def test_no_nan_reaches_an_observation_at_the_site_corner():
    env = small_env("random")
    env.reset(seed=0)
    env.unwrapped.core.pose[0] = [0.0, 0.0, 3.9]  # in the corner, facing out of the site
    obs = env.unwrapped.core.observe()[0]
    assert np.all(np.isfinite(obs)) and obs[1].max() == 1.0


@pytest.mark.parametrize("backend, scenario", [("taichi", "init"), ("light", "init"),
                                               ("light", ("init", "edge"))])
def test_vector_env_matches_single_envs(backend, scenario):
    """Env i of a vector env reset with seed S is the single env reset with seed S + i, step by step; in a
    mixed batch env i plays the (i mod n)-th scenario."""
    b, seed, steps = 3, 11, 3
    cfg = EnvConfig(max_actions=2)  # short episodes, so that an autoreset happens within the run
    venv = agpnet_taichi.GradingVectorEnv(num_envs=b, scenario=scenario, config=cfg, backend=backend, arch="cpu",
                                          autoreset_mode="same_step")
    names = (scenario,) if isinstance(scenario, str) else scenario
    singles = [GradingEnv(names[i % len(names)], cfg, backend=backend, arch="cpu") for i in range(b)]
    obs, _ = venv.reset(seed=seed)
    single_obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    assert all(np.array_equal(obs[i], single_obs[i]) for i in range(b))
    rng = np.random.default_rng(0)
    for _ in range(steps):
        actions = rng.integers(0, venv.single_action_space.nvec[0], size=(b, 2))
        obs, rewards, terminated, truncated, info = venv.step(actions)
        for i, env in enumerate(singles):
            o, r, te, tr, _ = env.step(actions[i])
            assert r == rewards[i] and te == terminated[i] and tr == truncated[i]
            if te or tr:
                assert np.array_equal(info["final_obs"][i], o)
                o, _ = env.reset()  # the single env's own generator continues, as the vector env's does
            assert np.array_equal(obs[i], o)
