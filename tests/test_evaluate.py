"""Evaluation: the vector env's DISABLED autoreset, seeded episodes on a queue of slots, the table and its files,
and the ``agpnet evaluate / render / collect`` commands. Light backend and short episodes throughout."""

import csv
import dataclasses
import json
import math
import sys
import types

import gymnasium as gym
import numpy as np
import pytest

from agpnet_taichi import __version__
from agpnet_taichi.cli import main
from agpnet_taichi.env import EnvConfig, GradingEnv, GradingVectorEnv
from agpnet_taichi.experiments.evaluate import (METRICS, Evaluation, evaluate, paired, paired_markdown, read_json,
                                                sign_test, to_markdown, write_csv, write_json)
from agpnet_taichi.policies import make_policy
from agpnet_taichi.env.episode import Episode
from agpnet_taichi.experiments.rollout import run_episodes

CFG = EnvConfig(max_actions=2)
LIGHT = dict(backend="light", arch="cpu")


def _disabled(num_envs: int, scenario: str = "continuous", backend: str = "light") -> GradingVectorEnv:
    return GradingVectorEnv(num_envs, scenario, CFG, autoreset_mode=gym.vector.AutoresetMode.DISABLED,
                            backend=backend, arch="cpu")


def _fail_env0(venv: GradingVectorEnv, obs: np.ndarray) -> np.ndarray:
    """Actions for which env 0 leaves the site (it is moved to a corner, facing out) and the others do not."""
    venv.core.pose[0] = [0.0, 0.0, 3.9]
    outside = np.flatnonzero(venv.core.observe()[0, 1].ravel() == 1.0)
    actions = np.tile([obs.shape[-1] * 4 + obs.shape[-1] // 2, obs.shape[-1] * 8 + obs.shape[-1] // 2],
                      (venv.num_envs, 1))
    actions[0] = outside[0], outside[0]
    return actions


def test_autoreset_mode_argument():
    assert GradingVectorEnv(1, "init", CFG, **LIGHT).metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    venv = GradingVectorEnv(1, "init", CFG, autoreset_mode="disabled", **LIGHT)
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.DISABLED
    assert GradingVectorEnv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP  # per instance
    assert GradingVectorEnv(1, "init", CFG, autoreset_mode="same_step", **LIGHT).autoreset_mode \
        == gym.vector.AutoresetMode.SAME_STEP
    for bad in ("next", "NEXT_STEP", None):
        with pytest.raises(ValueError, match="autoreset_mode.*disabled.*next_step.*same_step"):
            GradingVectorEnv(1, "init", CFG, autoreset_mode=bad, **LIGHT)


@pytest.mark.parametrize("backend", ["light", "taichi"])
def test_disabled_freezes_ended_envs_until_a_masked_reset(backend):
    venv = _disabled(3, backend=backend)
    obs, _ = venv.reset(seed=7)
    actions = _fail_env0(venv, obs)
    obs, reward, terminated, truncated, info = venv.step(actions)
    assert terminated[0] and not terminated[1:].any() and not truncated.any()
    frozen_heights, frozen_obs = venv.core.sim.heights()[0], obs[0].copy()
    frozen_info = {k: info[k][0] for k in ("volume", "height", "time", "total_reward", "actions")}
    frozen_traj, frozen_pose, frozen_rng = info["trajectory"][0].copy(), venv.core.pose[0].copy(), \
        venv.core.rngs[0].bit_generator.state
    # Env 0 is frozen: an action that would push is not run; the others run on, and end at max_actions.
    policy = make_policy("greedy", CFG)
    for step in range(2):
        actions = policy.act(obs)
        before = venv.core.sim.heights()
        obs, reward, terminated, truncated, info = venv.step(actions)
        after = venv.core.sim.heights()
        assert np.array_equal(after[0], frozen_heights) and np.array_equal(obs[0], frozen_obs)
        assert reward[0] == 0.0 and terminated[0] and not truncated[0]
        assert {k: info[k][0] for k in frozen_info} == frozen_info and info["legs"][0] == []
        assert np.array_equal(info["trajectory"][0], frozen_traj) and np.array_equal(venv.core.pose[0], frozen_pose)
        assert venv.core.rngs[0].bit_generator.state == frozen_rng  # no dumper draw
        if step == 0:
            assert not np.array_equal(after[1], before[1]) and not np.array_equal(after[2], before[2])  # pushed
    assert (terminated[1:] | truncated[1:]).all() and (info["actions"] == [1, 2, 2]).all()
    # Now all are frozen: nothing moves at all.
    heights = venv.core.sim.heights()
    obs2, reward, terminated2, truncated2, _ = venv.step(actions)
    assert np.array_equal(venv.core.sim.heights(), heights) and np.array_equal(obs2, obs)
    assert not reward.any() and np.array_equal(terminated2, terminated) and np.array_equal(truncated2, truncated)
    # A masked reset starts env 1 only, as GradingEnv reset with the same seed; the others stay as they were.
    mask = np.array([False, True, False])
    obs3, info3 = venv.reset(seed=100, options={"reset_mask": mask})
    single_obs, single_info = GradingEnv("continuous", CFG, backend=backend, arch="cpu").reset(seed=101)
    assert np.array_equal(obs3[1], single_obs) and info3["volume"][1] == single_info["volume"]
    assert np.array_equal(venv.core.sim.heights()[[0, 2]], heights[[0, 2]]) and np.array_equal(obs3[0], obs[0])
    seeds = [None, None, 55]
    obs4, _ = venv.reset(seed=seeds, options={"reset_mask": np.array([False, False, True])})
    assert np.array_equal(obs4[2], GradingEnv("continuous", CFG, backend=backend, arch="cpu").reset(seed=55)[0])
    _, reward, terminated, truncated, _ = venv.step(actions)
    assert reward[0] == 0.0 and terminated[0] and reward[1] != 0.0 and not terminated[1]  # env 1 runs again


def test_a_frozen_env_gets_no_second_dump():
    """The dumper's loads fall after action 4; an env frozen at 4 actions must not receive them again."""
    cfg = EnvConfig(max_actions=4)
    venv = GradingVectorEnv(1, "continuous", cfg, autoreset_mode="disabled", **LIGHT)
    obs, _ = venv.reset(seed=2)
    assert {d.after_action for d in venv.core.scenarios[0].dumps} == {4}
    policy = make_policy("greedy", cfg)
    ended = False
    while not ended:
        total = venv.core.sim.total_quanta()
        obs, _, terminated, truncated, info = venv.step(policy.act(obs))
        ended = bool(terminated[0] or truncated[0])
    assert info["actions"][0] == 4 and venv.core.sim.total_quanta()[0] > total[0]  # the loads fell
    heights, total = venv.core.sim.heights(), venv.core.sim.total_quanta()
    venv.step(policy.act(obs))
    assert np.array_equal(venv.core.sim.heights(), heights) and np.array_equal(venv.core.sim.total_quanta(), total)


def test_masked_reset_bad_input():
    venv = _disabled(2)
    with pytest.raises(ValueError, match="reset_mask.*every env"):
        venv.reset(seed=0, options={"reset_mask": np.array([True, False])})  # the first reset resets all
    venv.reset(seed=0)
    for bad in (np.array([1, 0]), np.array([True]), np.array([False, False])):
        with pytest.raises(ValueError, match="reset_mask"):
            venv.reset(seed=0, options={"reset_mask": bad})
    with pytest.raises(ValueError, match="frozen"):
        venv.core.step(np.zeros((2, 2), np.int64), frozen=np.array([1, 0]))


def test_same_step_mode_is_unchanged_by_the_frozen_mechanism():
    """With nothing frozen, the core steps exactly as before: the SAME_STEP env against single envs."""
    venv = GradingVectorEnv(2, "continuous", CFG, autoreset_mode="same_step", **LIGHT)
    singles = [GradingEnv("continuous", CFG, **LIGHT) for _ in range(2)]
    obs, _ = venv.reset(seed=3)
    assert all(np.array_equal(obs[i], env.reset(seed=3 + i)[0]) for i, env in enumerate(singles))
    policy = make_policy("greedy", CFG)
    for _ in range(3):
        actions = policy.act(obs)
        obs, rewards, terminated, truncated, _ = venv.step(actions)
        for i, env in enumerate(singles):
            o, r, te, tr, _ = env.step(actions[i])
            assert r == rewards[i] and te == terminated[i] and tr == truncated[i]
            if te or tr:
                o, _ = env.reset()
            assert np.array_equal(obs[i], o)


def _equal_episodes(a: Episode, b: Episode) -> bool:
    for f in dataclasses.fields(Episode):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and np.array_equal(x, y)):
                return False
        elif x != y:
            return False
    return True


@pytest.mark.parametrize("policy", ["snp", "greedy"])
def test_run_episodes_do_not_depend_on_num_envs(policy):
    cfg = EnvConfig(max_actions=5)  # past the dumper's loads (after action 4)
    one = run_episodes(policy, "continuous", 4, seed=5, config=cfg, num_envs=1, record_maps=[2], **LIGHT)
    three = run_episodes(policy, "continuous", 4, seed=5, config=cfg, num_envs=3, record_maps=[2], **LIGHT)
    assert [e.seed for e in one] == [5, 6, 7, 8] and max(e.length for e in one) == 5
    assert all(_equal_episodes(a, b) for a, b in zip(one, three, strict=True))


def test_run_episodes_match_single_env_rollouts_and_fill_every_field():
    cfg = EnvConfig(max_actions=3)
    policy = make_policy("greedy", cfg)
    episodes = run_episodes(policy, "edge", 3, seed=20, config=cfg, num_envs=2, record_maps=True, **LIGHT)
    rc = cfg.reward
    for k, ep in enumerate(episodes):
        env = GradingEnv("edge", cfg, **LIGHT)
        obs, info0 = env.reset(seed=20 + k)
        rewards, observations, poses, maps = [], [obs], [env.core.pose[0].copy()], \
            [(env.sim.heights()[0] - env.sim.target()[0]).astype(np.float32)]
        terminated = truncated = False
        while not (terminated or truncated):
            obs, r, terminated, truncated, info = env.step(policy.act(obs[None])[0])
            rewards.append(r)
            observations.append(obs)
            poses.append(env.core.pose[0].copy())
            maps.append((env.sim.heights()[0] - env.sim.target()[0]).astype(np.float32))
        t = len(rewards)
        assert ep.policy == "greedy" and ep.scenario == "edge" and ep.seed == 20 + k and ep.length == t
        assert ep.observations.dtype == np.float32 and np.array_equal(ep.observations, np.array(observations[:-1]))
        assert ep.actions.shape == (t, 2) and ep.actions.dtype == np.int64
        assert np.array_equal(ep.rewards, rewards) and ep.total_reward == pytest.approx(sum(rewards))
        assert np.array_equal(ep.poses, np.array(poses)) and np.array_equal(ep.trajectory, info["trajectory"])
        assert ep.maps.shape == (t + 1, *cfg.sim.shape) and ep.maps.dtype == np.float32
        assert np.array_equal(ep.maps, np.array(maps))
        sc = env.core.scenarios[0]
        assert np.array_equal(ep.target_zone, sc.target > sc.base)
        assert (ep.volume, ep.height, ep.time, ep.total_reward) == (info["volume"], info["height"], info["time"],
                                                                    info["total_reward"])
        assert (ep.volume_first, ep.height_first) == (info0["volume"], info0["height"])
        assert ep.done == (terminated and ep.volume <= rc.done_fraction * ep.to_grade)
        assert ep.failed == (terminated and not ep.done) and ep.truncated == truncated


def test_run_episodes_record_maps_subset_and_bad_input():
    eps = run_episodes("random", "init", 3, seed=0, config=CFG, record_maps={1}, **LIGHT)
    assert [e.maps is not None for e in eps] == [False, True, False]
    assert eps[0].target_zone is None and eps[1].target_zone.dtype == bool
    for kwargs, match in ((dict(policy="expert"), "policy"), (dict(policy=object()), "policy"),
                          (dict(scenario="desert"), "scenario"), (dict(episodes=0), "episodes"),
                          (dict(num_envs=0), "num_envs"), (dict(record_maps=[3]), r"record_maps.*\[0, 3\)"),
                          (dict(config="small"), "config")):
        args = dict(policy="snp", scenario="init", episodes=3, seed=0, config=CFG, **LIGHT)
        args.update(kwargs)
        with pytest.raises(ValueError, match=match):
            run_episodes(**args)


def _evaluate(**kw):
    args = dict(policies=["snp", "random"], scenarios=["init", "edge"], episodes=2, seed=3, config=CFG, **LIGHT)
    args.update(kw)
    return evaluate(**args)


def test_evaluate_is_seeded_and_its_table_comes_from_the_episodes(tmp_path):
    a, b = _evaluate(), _evaluate(num_envs=1)
    assert a.table["snp"] == b.table["snp"]  # the deterministic policy, on another batch size
    c = _evaluate()
    assert c.table == a.table and c.meta == a.meta
    assert list(a.table) == ["snp", "random"] and all(list(v) == ["init", "edge"] for v in a.table.values())
    for policy, per_scenario in a.table.items():
        for scenario, stats in per_scenario.items():
            eps = a.episodes[policy][scenario]
            assert [e.seed for e in eps] == [3, 4] and all(e.policy == policy for e in eps)
            for m in METRICS:
                values = [e.metrics()[m] for e in eps]
                mean = sum(values) / len(values)
                std = (sum((v - mean) ** 2 for v in values) / len(values)) ** 0.5  # ddof = 0
                assert stats[m]["mean"] == pytest.approx(mean, rel=1e-12, abs=1e-15)
                assert stats[m]["std"] == pytest.approx(std, rel=1e-9, abs=1e-12)
                assert a.values[policy][scenario][m] == values
    assert a.meta == {"seed": 3, "episodes": 2, "scenarios": ["init", "edge"], "policies": ["snp", "random"],
                      "backend": "light", "storage": "ndarray", "config": a.meta["config"], "version": __version__,
                      "format": 2}
    assert a.meta["config"]["max_actions"] == 2 and a.meta["config"]["sim"]["shape"] == list(CFG.sim.shape)

    path = write_json(a, tmp_path / "eval.json")
    data = json.loads(path.read_text())
    assert data == a.to_dict() and set(data) == {"snp", "random", "episodes", "meta"}
    assert data["episodes"] == a.values
    back = read_json(path)
    assert back.table == a.table and back.meta == a.meta and back.values == a.values and back.episodes == {}
    assert to_markdown(back) == to_markdown(a)
    with write_csv(a, tmp_path / "eval.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 2 * len(METRICS) and list(rows[0]) == ["policy", "scenario", "metric", "mean", "std"]
    for row in rows:
        stat = a.table[row["policy"]][row["scenario"]][row["metric"]]
        assert (float(row["mean"]), float(row["std"])) == (stat["mean"], stat["std"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.csv", "eval.json"]  # no temporary files left


def test_markdown_table_layout():
    ev = Evaluation({"snp": {"init": {m: {"mean": 0.5, "std": 0.25} for m in METRICS}}},
                    {"seed": 0, "episodes": 4, "backend": "light"})
    lines = to_markdown(ev).splitlines()
    assert lines[0] == "| policy | scenario | volume (m³) | height (m) | time (s) | reward | done rate |"
    assert lines[2] == "| snp | init | 0.500 ± 0.250 | 0.5000 ± 0.2500 | 0.5 ± 0.2 | 0.50 ± 0.25 | 0.50 ± 0.25 |"


def test_evaluate_bad_input(tmp_path):
    for kwargs, match in ((dict(policies=["snp", "expert"]), r"policies.*\('snp', 'random', 'greedy', 'agpnet', 'rl_init', 'rl_mix'\)"),
                          (dict(policies=[]), "policies"), (dict(policies=["snp", "snp"]), "policies"),
                          (dict(scenarios=["moon"]), "scenarios.*'init'"), (dict(episodes=0), "episodes.*>= 1"),
                          (dict(episodes=1.5), "episodes"), (dict(backend="gpu"), "backend"),
                          (dict(storage="disk"), "storage"), (dict(arch="tpu"), "arch"),
                          (dict(num_envs=0), r"num_envs.*\[1, 4096\]"), (dict(record_maps=[5]), "record_maps"),
                          (dict(config={}), "config")):
        with pytest.raises(ValueError, match=match):
            _evaluate(**kwargs)
    with pytest.raises(ValueError, match="format"):
        (tmp_path / "x.json").write_text(json.dumps({"meta": {"format": 99}}))
        read_json(tmp_path / "x.json")


def test_cli_evaluate_end_to_end(tmp_path, capsys):
    j, c = tmp_path / "out" / "table.json", tmp_path / "table.csv"
    assert main(["evaluate", "--policy", "snp", "greedy", "--scenario", "init", "edge", "--episodes", "2",
                 "--seed", "1", "--backend", "light", "--arch", "cpu", "--max-actions", "2", "--num-envs", "2",
                 "--json", str(j), "--csv", str(c)]) == 0
    out = capsys.readouterr().out
    assert "| policy | scenario | volume (m³)" in out and "| greedy | edge |" in out and f"json: {j}" in out
    data = json.loads(j.read_text())
    assert data["meta"]["policies"] == ["snp", "greedy"] and data["meta"]["scenarios"] == ["init", "edge"]
    assert data["meta"]["episodes"] == 2 and data["meta"]["seed"] == 1 and data["meta"]["backend"] == "light"
    assert data["meta"]["config"]["max_actions"] == 2
    expected = evaluate(["snp", "greedy"], ["init", "edge"], 2, seed=1, config=EnvConfig(max_actions=2), **LIGHT)
    assert {k: v for k, v in data.items() if k not in ("meta", "episodes")} == expected.table
    assert data["episodes"] == expected.values
    rows = list(csv.reader(c.open()))
    assert rows[0] == ["policy", "scenario", "metric", "mean", "std"] and len(rows) == 1 + 2 * 2 * len(METRICS)
    assert {(r[0], r[1]) for r in rows[1:]} == {("snp", "init"), ("snp", "edge"), ("greedy", "init"),
                                                ("greedy", "edge")}
    with pytest.raises(SystemExit):
        main(["evaluate", "--policy", "snp", "snp", "--backend", "light"])


def test_read_json_reads_format_1_and_checks_the_episodes(tmp_path):
    ev = _evaluate()
    old = {**ev.table, "meta": {**ev.meta, "format": 1}}  # the layout before per-episode values
    (tmp_path / "old.json").write_text(json.dumps(old))
    back = read_json(tmp_path / "old.json")
    assert back.table == ev.table and back.values == {} and back.meta["format"] == 1
    short = ev.to_dict()
    short["episodes"]["snp"]["init"]["reward"] = short["episodes"]["snp"]["init"]["reward"][:1]
    (tmp_path / "short.json").write_text(json.dumps(short))
    with pytest.raises(ValueError, match=r"episodes\['snp'\]\['init'\].*meta.episodes \(2\)"):
        read_json(tmp_path / "short.json")


def _values(evaluation: dict, seed: int, episodes: int) -> Evaluation:
    """An Evaluation of hand-made per-episode rewards ``{policy: {scenario: [reward of episode k]}}``."""
    values = {p: {s: {m: list(v) if m == "reward" else [0.0] * episodes for m in METRICS} for s, v in per.items()}
              for p, per in evaluation.items()}
    return Evaluation({p: {s: {} for s in per} for p, per in evaluation.items()},
                      {"seed": seed, "episodes": episodes, "backend": "light", "storage": "ndarray", "config": {}},
                      values=values)


def test_sign_test_is_the_exact_binomial_tail():
    assert sign_test(0, 5) == 2 / 32 and sign_test(5, 0) == 2 / 32
    assert sign_test(1, 9) == 2 * (1 + 10) / 1024 and sign_test(3, 3) == 1.0 and sign_test(0, 0) == 1.0
    assert sign_test(2, 3) == 1.0  # 2 * (1 + 5 + 10) / 32 > 1
    for wins, losses in [(40, 60), (7, 23), (100, 101)]:   # against the tail summed exactly in integers
        n, k = wins + losses, min(wins, losses)
        assert sign_test(wins, losses) == pytest.approx(min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1))
                                                            / 2 ** n), rel=1e-12)


def test_paired_pools_seed_sets_and_pairs_episodes_by_seed():
    a = _values({"snp": {"init": [1.0, 2.0, 3.0], "edge": [0.0, 0.0, 5.0]},
                 "agpnet": {"init": [2.0, 2.0, 5.0], "edge": [1.0, -1.0, 5.0]}}, seed=10, episodes=3)
    b = _values({"snp": {"init": [4.0]}, "agpnet": {"init": [8.0]}}, seed=20, episodes=1)
    result = paired([a, b], "snp")
    assert list(result) == ["agpnet"] and list(result["agpnet"]) == ["init", "edge", "all"]
    init = result["agpnet"]["init"]  # differences 1, 0, 2, 4
    assert init["n"] == 4 and init["difference"] == 1.75 and init["baseline"] == 2.5 and init["policy"] == 4.25
    assert init["se"] == pytest.approx(np.std([1, 0, 2, 4], ddof=1) / 2, rel=1e-12)
    assert (init["wins"], init["losses"], init["ties"]) == (3, 0, 1) and init["p_sign"] == 0.25
    edge = result["agpnet"]["edge"]  # differences 1, -1, 0
    assert edge["difference"] == 0.0 and (edge["wins"], edge["losses"], edge["ties"]) == (1, 1, 1)
    assert edge["se"] == pytest.approx(np.std([1, -1, 0], ddof=1) / 3 ** 0.5) and edge["p_sign"] == 1.0
    pooled = result["agpnet"]["all"]
    assert pooled["n"] == 7 and pooled["difference"] == pytest.approx(7 / 7) and pooled["wins"] == 4
    assert paired([b], "snp")["agpnet"]["init"]["se"] is None  # one pair: no spread
    text = paired_markdown(result, "snp")
    assert "| agpnet | init | 4 | 2.50 | 4.25 | +1.75 ± 0.85 | 3 / 0 / 1 | 0.25 |" in text
    # the same episodes with the roles swapped give the opposite difference
    swapped = paired([a, b], "agpnet")["snp"]["init"]
    assert swapped["difference"] == -1.75 and (swapped["wins"], swapped["losses"]) == (0, 3)


def test_paired_bad_input():
    a = _values({"snp": {"init": [1.0, 2.0]}, "agpnet": {"init": [2.0, 2.0]}}, seed=0, episodes=2)
    overlapping = _values({"snp": {"init": [1.0]}, "agpnet": {"init": [2.0]}}, seed=1, episodes=1)
    with pytest.raises(ValueError, match="repeats init seed 1"):
        paired([a, overlapping], "snp")
    with pytest.raises(ValueError, match="baseline 'greedy'"):
        paired([a], "greedy")
    with pytest.raises(ValueError, match="metric must be one of"):
        paired([a], "snp", metric="speed")
    with pytest.raises(ValueError, match="non-empty"):
        paired([], "snp")
    other = _values({"snp": {"init": [1.0]}, "agpnet": {"init": [2.0]}}, seed=5, episodes=1)
    other.meta["backend"] = "taichi"
    with pytest.raises(ValueError, match="evaluation 1 must have the backend"):
        paired([a, other], "snp")
    with pytest.raises(ValueError, match="besides 'snp'"):
        paired([_values({"snp": {"init": [1.0]}}, seed=0, episodes=1)], "snp")
    with pytest.raises(ValueError, match="format 1"):
        paired([Evaluation({"snp": {}}, {"seed": 0})], "snp")
    unseeded = _values({"snp": {"init": [1.0]}, "agpnet": {"init": [2.0]}}, seed=5, episodes=1)
    del unseeded.meta["seed"]
    with pytest.raises(ValueError, match="evaluation 0 must have an integer meta.seed"):
        paired([unseeded], "snp")


def test_cli_paired(tmp_path, capsys):
    common = ["--policy", "snp", "greedy", "--scenario", "init", "--backend", "light", "--arch", "cpu",
              "--max-actions", "2"]
    for seed, episodes in ((0, 2), (2, 1)):
        assert main(["evaluate", *common, "--episodes", str(episodes), "--seed", str(seed), "--json",
                     str(tmp_path / f"e{seed}.json")]) == 0
    capsys.readouterr()
    assert main(["paired", str(tmp_path / "e0.json"), str(tmp_path / "e2.json"), "--metric", "volume"]) == 0
    out = capsys.readouterr().out
    expected = paired([read_json(tmp_path / "e0.json"), read_json(tmp_path / "e2.json")], "snp", "volume")
    assert out.strip() == paired_markdown(expected, "snp", "volume") and expected["greedy"]["init"]["n"] == 3
    for argv, match in (([str(tmp_path / "e0.json"), str(tmp_path / "e0.json")], "repeats init seed 0"),
                        ([str(tmp_path / "missing.json")], "missing.json must be an agpnet evaluate --json file")):
        with pytest.raises(SystemExit):
            main(["paired", *argv])
        assert match in capsys.readouterr().err


@pytest.fixture
def fake_figures(monkeypatch):
    """Stands in for ``agpnet_taichi.experiments.figures`` (another module's job): records the calls, writes one
    file."""
    calls = []

    def write_episode_figures(episode, config, out_dir, prefix):
        calls.append((episode, config, out_dir, prefix))
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / f"{prefix}.txt"
        path.write_text(str(episode.maps.shape))
        return [path]

    monkeypatch.setitem(sys.modules, "agpnet_taichi.experiments.figures",
                        types.SimpleNamespace(write_episode_figures=write_episode_figures))
    return calls


def test_cli_figures_and_render(tmp_path, capsys, fake_figures):
    figs = tmp_path / "figs"
    assert main(["evaluate", "--policy", "snp", "--scenario", "init", "edge", "--episodes", "2", "--backend",
                 "light", "--arch", "cpu", "--max-actions", "2", "--figures", str(figs)]) == 0
    assert [c[3] for c in fake_figures] == ["snp_init_ep0", "snp_edge_ep0"]
    assert all(c[0].seed == 0 and c[0].maps is not None and c[1].max_actions == 2 for c in fake_figures)
    assert f"figure: {figs / 'snp_init_ep0.txt'}" in capsys.readouterr().out
    fake_figures.clear()
    assert main(["render", "--policy", "greedy", "--scenario", "edge", "--seed", "4", "--out", str(figs),
                 "--backend", "light", "--arch", "cpu", "--max-actions", "2"]) == 0
    (episode, config, out_dir, prefix), = fake_figures
    assert episode.seed == 4 and episode.policy == "greedy" and out_dir == figs and prefix == "greedy_edge_seed4"
    assert episode.maps.shape == (episode.length + 1, *config.sim.shape)
    assert f"figure: {figs / 'greedy_edge_seed4.txt'}" in capsys.readouterr().out


def test_cli_render_under_noise(tmp_path, capsys, fake_figures):
    """render takes the noise flags: the episode runs under them (its observations differ from the clean run's,
    its true path is what the figures draw), and a bad level is refused, naming the flag, before anything runs."""
    run = ["render", "--policy", "snp", "--scenario", "init", "--seed", "4", "--out", str(tmp_path), "--backend",
           "light", "--arch", "cpu", "--max-actions", "2"]
    assert main(run) == 0 and main([*run, "--height-noise", "0.05", "0.2"]) == 0
    (clean, *_), (noisy, *_) = fake_figures
    assert not np.array_equal(clean.observations[0], noisy.observations[0])
    assert noisy.maps.shape == clean.maps.shape and np.array_equal(clean.maps[0], noisy.maps[0])
    with pytest.raises(SystemExit):
        main([*run, "--height-noise", "0.05", "1.5"])
    assert "--height-noise" in capsys.readouterr().err and len(fake_figures) == 2


def test_cli_collect(tmp_path, capsys):
    from agpnet_taichi.env import dataset

    out = tmp_path / "snp.npz"
    assert main(["collect", "--policy", "snp", "--scenario", "init", "--episodes", "2", "--out", str(out),
                 "--backend", "light", "--arch", "cpu", "--max-actions", "2"]) == 0
    data = dataset.load_dataset(out)
    assert data.episodes() == 2
    assert f"dataset: {out}: 2 episodes, {len(data)} steps" in capsys.readouterr().out


def test_sampled_actions_are_seeded_recorded_and_not_pooled_with_the_argmax(tmp_path):
    """--sample: a network policy draws from its heads: the same seed gives the same episodes, another seed other
    ones, the argmax others again; the meta says so, and paired refuses to pool sampled with argmax files."""
    from agpnet_taichi.experiments.evaluate import evaluate, paired

    config = dataclasses.replace(EnvConfig(), max_actions=3)
    runs = {key: evaluate(["agpnet", "snp"], ["init"], 3, seed=seed, config=config, backend="light", sample=sample)
            for key, (seed, sample) in {"a": (0, True), "a2": (0, True), "b": (1, True), "argmax": (0, False)}.items()}
    actions = {k: [ep.actions.tolist() for ep in r.episodes["agpnet"]["init"]] for k, r in runs.items()}
    assert actions["a"] == actions["a2"] and actions["a"] != actions["argmax"]
    assert runs["a"].meta["sample"] is True and "sample" not in runs["argmax"].meta
    assert [ep.actions.tolist() for ep in runs["a"].episodes["snp"]["init"]] == \
        [ep.actions.tolist() for ep in runs["argmax"].episodes["snp"]["init"]]  # SnP does not sample
    with pytest.raises(ValueError, match="sample of evaluation 0"):
        paired([runs["argmax"], runs["b"]], baseline="snp")
