"""GradingVectorEnv follows Gymnasium 1.x's vector conventions: against a SyncVectorEnv of GradingEnvs in every
autoreset mode (observations, rewards, flags and infos with their _key masks), Gymnasium's vector wrappers,
unseeded resets, state and peeks with the autoreset bookkeeping, and bad input."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import NormalizeReward, RecordEpisodeStatistics

from agpnet_taichi import SimConfig
from agpnet_taichi.env import EnvConfig, GradingEnv, GradingVectorEnv
from agpnet_taichi.env.scenarios import ScenarioConfig
from agpnet_taichi.sim.observation import ObservationConfig

TINY = EnvConfig(sim=SimConfig.small_dozer(shape=(64, 128)), scenario=ScenarioConfig(rows=1, dump_every=2),
                 observation=ObservationConfig(view=(64, 64)), max_actions=3)
"""(2, 8, 8) observations, three actions an episode (they end by failing or truncating), the dumper's load
after the second (drawn from the env's generator within a step)."""
B, MODES = 3, list(AutoresetMode)


def _pair(mode, backend="light", config=TINY, scenario="continuous"):
    """The vector env and a SyncVectorEnv of B GradingEnvs alike."""
    venv = GradingVectorEnv(B, scenario, config, backend=backend, arch="cpu", autoreset_mode=mode)
    sync = gym.vector.SyncVectorEnv([lambda: GradingEnv(scenario, config, backend=backend, arch="cpu")] * B,
                                    autoreset_mode=mode)
    return venv, sync


def _actions(obs, rng, fail=0.3):
    """Per env two pixels inside the site (they run), or with probability ``fail`` one outside (it fails)."""
    out = []
    for o in obs:
        outside = o[1].ravel() == 1.0
        pool = np.flatnonzero(outside if outside.any() and rng.random() < fail else ~outside)
        out.append(rng.choice(pool, 2))
    return np.array(out, np.int64)


def _same(a, b, path="info"):
    """Exact equality: dict keys, array dtypes and values, object arrays and lists element by element."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for k in a:
            _same(a[k], b[k], f"{path}[{k!r}]")
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        _same(dataclasses.asdict(a), dataclasses.asdict(b), path)
    elif isinstance(a, np.ndarray) and a.dtype != object:
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b), path
    elif isinstance(a, (np.ndarray, list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    else:
        assert type(a) is type(b) and a == b, path


def _run(venv, sync, steps, seed=5):
    """Step both alike; returns the number of episode ends and the info keys seen. DISABLED: the ended envs are
    reset with a mask (what SyncVectorEnv demands), by seed every other time."""
    rng = np.random.default_rng(seed)
    obs, info = venv.reset(seed=seed)
    s_obs, s_info = sync.reset(seed=seed)
    _same((obs, info), (s_obs, s_info))
    ends, keys = 0, set()
    for t in range(steps):
        actions = _actions(obs, rng)
        out, s_out = venv.step(actions), sync.step(actions)
        _same(out, s_out, f"step {t}")
        obs, ended = out[0], out[2] | out[3]
        ends, keys = ends + int(ended.sum()), keys | set(out[4])
        if venv.autoreset_mode == AutoresetMode.DISABLED and ended.any():
            seeds = [100 * t + i if t % 2 else None for i in range(B)]
            reset = venv.reset(seed=seeds, options={"reset_mask": ended.copy()})
            _same(reset, sync.reset(seed=seeds, options={"reset_mask": ended.copy()}), f"reset {t}")
            obs = reset[0]
    return ends, keys


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
def test_matches_sync_vector_env(mode):
    venv, sync = _pair(mode)
    assert venv.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"] == mode
    assert venv.observation_space == sync.observation_space and venv.action_space == sync.action_space
    ends, keys = _run(venv, sync, 12)
    assert ends >= 6  # several ends of each env's episodes, of both kinds (test_episode_ends_of_both_kinds...)
    assert (keys >= {"final_obs", "_final_obs", "final_info", "_final_info"}) == (mode == AutoresetMode.SAME_STEP)
    assert keys >= {"volume", "_volume", "trajectory", "_trajectory", "legs", "_legs"}


def test_matches_sync_vector_env_on_taichi():
    venv, sync = _pair(AutoresetMode.NEXT_STEP, backend="taichi", config=EnvConfig(max_actions=2), scenario="init")
    assert _run(venv, sync, 5)[0] >= 3


def test_episode_ends_of_both_kinds_are_exercised():
    venv, _ = _pair(AutoresetMode.NEXT_STEP)
    rng = np.random.default_rng(5)
    obs, _ = venv.reset(seed=5)
    seen = {"failed": 0, "truncated": 0}
    for _ in range(12):
        obs, _, terminated, truncated, info = venv.step(_actions(obs, rng))
        seen["failed"] += int((terminated & info["failed"]).sum())
        seen["truncated"] += int(truncated.sum())
    assert min(seen.values()) >= 2, seen


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP], ids=lambda m: m.name)
def test_gymnasium_vector_wrappers_run_as_on_sync(mode):
    envs = [NormalizeReward(RecordEpisodeStatistics(env)) for env in _pair(mode)]
    rng = np.random.default_rng(1)
    obs = [env.reset(seed=1)[0] for env in envs][0]
    for _ in range(10):
        actions = _actions(obs, rng)
        (obs, reward, *_, info), (_, s_reward, *_, s_info) = (env.step(actions) for env in envs)
        assert np.array_equal(reward, s_reward)
        assert ("episode" in info) == ("episode" in s_info)
        if "episode" in info:
            assert np.array_equal(info["_episode"], s_info["_episode"])
            assert all(np.array_equal(info["episode"][k], s_info["episode"][k]) for k in "rl")
    stats = [env.env for env in envs]
    assert stats[0].episode_count == stats[1].episode_count >= 3
    assert list(stats[0].return_queue) == list(stats[1].return_queue)
    assert list(stats[0].length_queue) == list(stats[1].length_queue)


def test_unseeded_reset_continues_each_envs_generator():
    """A second, unseeded reset after a seeded one is the same in two instances (and in SyncVectorEnv): every env
    goes on with its own generator. The first-ever unseeded reset draws fresh entropy."""
    outs = []
    for env in (*(GradingVectorEnv(B, "random", TINY, backend="light") for _ in range(2)),
                _pair(AutoresetMode.NEXT_STEP, scenario="random")[1]):
        env.reset(seed=9)
        env.step(np.zeros((B, 2), np.int64))
        outs.append((env.reset(), env.reset(options={})))
    _same(outs[0], outs[1])
    _same(outs[0], outs[2])
    assert not np.array_equal(outs[0][0][0], outs[0][1][0])  # the generators moved on
    fresh = [GradingVectorEnv(B, "random", TINY, backend="light").reset()[0] for _ in range(2)]
    assert not np.array_equal(*fresh)
    # A masked reset without seeds continues the masked envs' generators too, in DISABLED as in SyncVectorEnv.
    venv, sync = _pair(AutoresetMode.DISABLED, scenario="random")
    mask = np.array([True, False, True])
    for env in (venv, sync):
        env.reset(seed=4)
    _same(venv.reset(options={"reset_mask": mask}), sync.reset(options={"reset_mask": mask.copy()}))


def test_disabled_masked_reset_infos_and_frozen_envs():
    """DISABLED as rollout.run_episodes uses it: a masked reset's infos hold the masked envs only; an ended env
    stepped again is frozen (SyncVectorEnv would fail) with its flags, observation and info as at the end."""
    venv = GradingVectorEnv(B, "continuous", TINY, backend="light", autoreset_mode="disabled")
    obs, _ = venv.reset(seed=3)
    rng = np.random.default_rng(3)
    ended = np.zeros(B, bool)
    while not ended.all():
        obs, reward, terminated, truncated, info = venv.step(_actions(obs, rng))
        if ended.any():
            assert not reward[ended].any() and (terminated | truncated)[ended].all()
            _same({k: info[k][ended] for k in ("volume", "actions", "total_reward")}, last)
            assert np.array_equal(obs[ended], last_obs)
        newly = (terminated | truncated) & ~ended
        ended |= newly
        last = {k: info[k][ended] for k in ("volume", "actions", "total_reward")}
        last_obs = obs[ended].copy()
    mask = np.array([False, True, False])
    obs2, info2 = venv.reset(seed=[None, 42, None], options={"reset_mask": mask})
    single_obs, single_info = GradingEnv("continuous", TINY, backend="light").reset(seed=42)
    assert np.array_equal(obs2[1], single_obs) and np.array_equal(obs2[[0, 2]], obs[[0, 2]])
    assert np.array_equal(info2["_volume"], mask) and info2["volume"][1] == single_info["volume"]
    _, reward, terminated, truncated, _ = venv.step(_actions(obs2, rng, fail=0.0))
    assert not (terminated | truncated)[1] and reward[1] != 0 and not reward[[0, 2]].any()


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
def test_save_restore_and_peek_keep_the_autoreset_bookkeeping(mode):
    """Saved right after episodes ended (NEXT_STEP: their reset pending; DISABLED: frozen), a restored env steps
    as the original did, and the peek's rewards are the step's, leaving the state as it was."""
    venv = GradingVectorEnv(B, "continuous", TINY, backend="light", autoreset_mode=mode)
    rng = np.random.default_rng(2)
    obs, _ = venv.reset(seed=2)
    for _ in range(8):
        obs, _, terminated, truncated, _ = venv.step(_actions(obs, rng))
        if (terminated | truncated).any() and not (terminated | truncated).all():
            break
    assert (terminated | truncated).any()
    state, actions = venv.save_state(), _actions(obs, rng, fail=0.0)
    peeked = venv.peek_rewards(actions)
    first = venv.step(actions)
    assert np.array_equal(peeked, first[1])
    if mode != AutoresetMode.SAME_STEP:
        assert not first[1][terminated | truncated].any()
    venv.restore_state(state)
    _same(venv.step(actions), first)
    venv.restore_state(state)
    _same(venv.save_state(), state, "state")


def test_next_step_resets_the_ended_envs_in_one_batch_and_observes_once(monkeypatch):
    venv = GradingVectorEnv(B, "continuous", TINY, backend="light")
    obs, _ = venv.reset(seed=0)
    calls = []
    for name in ("reset_envs", "observe"):
        method = getattr(venv.core, name)
        monkeypatch.setattr(venv.core, name, lambda *a, _m=method, _n=name: calls.append((_n, a)) or _m(*a))
    venv.core.pose[0] = [0.0, 0.0, 3.9]  # env 0 faces out of the site: its next action fails
    outside = np.flatnonzero(venv.core.observe()[0, 1].ravel() == 1.0)[0]
    actions = _actions(obs, np.random.default_rng(0), fail=0.0)
    actions[0] = outside
    calls.clear()
    _, reward, terminated, truncated, _ = venv.step(actions)
    assert terminated[0] and not (terminated | truncated)[1:].any() and [c[0] for c in calls] == ["observe"]
    calls.clear()
    _, reward, terminated, truncated, info = venv.step(np.zeros((B, 2), np.int64))
    assert [c[0] for c in calls] == ["reset_envs", "observe"] and list(calls[0][1][0]) == [0]
    assert reward[0] == 0.0 and not terminated[0] and not truncated[0] and info["actions"][0] == 0


def test_bad_input_changes_nothing():
    for bad in ("next", "NEXT_STEP", None, 1):
        with pytest.raises(ValueError, match="autoreset_mode.*disabled.*next_step.*same_step"):
            GradingVectorEnv(1, "init", TINY, backend="light", autoreset_mode=bad)
    assert GradingVectorEnv(1, "init", TINY, backend="light", autoreset_mode="SameStep").autoreset_mode \
        == AutoresetMode.SAME_STEP  # Gymnasium's own names too
    venv = GradingVectorEnv(B, "continuous", TINY, backend="light")
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((B, 2), np.int64))
    obs, _ = venv.reset(seed=0)
    for seed in (-1, 1.5, [1, 2], [0, 1, -2], "0", True):
        with pytest.raises(ValueError, match="seed"):
            venv.reset(seed=seed)
    for options in ({"reset_mask": [True] * B}, {"reset_mask": np.ones(B, int)}, {"reset_mask": np.zeros(B, bool)},
                    [("reset_mask", None)]):
        with pytest.raises(ValueError, match="options"):
            venv.reset(options=options)
    venv.core.pose[0] = [0.0, 0.0, 3.9]
    outside = np.flatnonzero(venv.core.observe()[0, 1].ravel() == 1.0)[0]
    assert venv.step(np.array([[outside, outside], [0, 0], [0, 0]]))[2][0]  # env 0's reset is pending
    state = venv.save_state()
    with pytest.raises(ValueError, match="action"):
        venv.step(np.full((B, 2), venv.single_action_space.nvec[0]))
    _same(venv.save_state(), state, "state")  # the pending reset did not happen


def test_info_trajectory_is_a_list_of_poses():
    """Not an array: trajectories differ in length from env to env, and VectorEnv._add_info stacks arrays of one
    shape only."""
    env = GradingEnv("continuous", TINY, backend="light")
    _, info = env.reset(seed=0)
    assert isinstance(info["trajectory"], list) and np.array(info["trajectory"]).shape == (1, 3)
