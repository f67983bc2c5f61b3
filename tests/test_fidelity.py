"""``agpnet fidelity``: the Taichi backend against the light one, on tiny configurations."""

import dataclasses
import json

import numpy as np
import pytest

from agpnet_taichi.cli import main
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.env.scenarios import apply_scenario, make_scenario
from agpnet_taichi.experiments.fidelity import compare_traces, rankings, replay_actions
from agpnet_taichi.experiments.rollout import run_episodes
from agpnet_taichi.sim import SoilSim

CONFIG = dataclasses.replace(EnvConfig(), max_actions=2)
PNG = b"\x89PNG\r\n\x1a\n"
FILES = ["fidelity.json", "fidelity.md", "fidelity_difference.png", "fidelity_volume.png"]


@pytest.fixture(scope="module")
def actions():
    (episode,) = run_episodes("snp", "init", 1, seed=5, config=CONFIG, backend="light")
    return episode.actions


@pytest.mark.parametrize("backend", ["taichi", "light"])
def test_a_backend_against_itself_has_zero_rmse(actions, backend):
    a = replay_actions(actions, "init", 5, CONFIG, backend=backend, arch="cpu")
    b = replay_actions(actions, "init", 5, CONFIG, backend=backend, arch="cpu")
    steps = compare_traces(a, b)
    assert len(steps["rmse"]) == len(actions) + 1
    assert steps["rmse"] == [0.0] * (len(actions) + 1) and max(steps["p95"]) == 0.0
    assert np.array_equal(a.maps, b.maps) and np.array_equal(a.durations, b.durations)
    assert a.volumes[0] > a.volumes[-1]  # the actions graded something


def test_both_backends_deposit_the_same_piles_and_light_can_start_from_taichis_settled_heights(actions):
    config = CONFIG.sim
    deposited = []
    for backend in ("taichi", "light"):
        sim = SoilSim(config, backend=backend, arch="cpu")
        sc = make_scenario("init", config, CONFIG.scenario, np.random.default_rng(5))
        apply_scenario(sim, sc, settle=False)
        deposited.append(sim.heights()[0])
    assert np.array_equal(deposited[0], deposited[1])  # the same seed, the same piles, in whole quanta
    t = replay_actions(actions, "init", 5, CONFIG, backend="taichi", arch="cpu")
    light = replay_actions(actions, "init", 5, CONFIG, backend="light", arch="cpu")
    # Taichi settles the piles to repose at reset, light keeps them: different heights, the same volume.
    assert np.isclose(t.start.sum(), light.start.sum(), rtol=0, atol=1e-6)
    alike = replay_actions(actions, "init", 5, CONFIG, backend="light", arch="cpu", start=t.start)
    assert np.array_equal(alike.start, t.start)
    assert compare_traces(t, alike)["rmse"][0] == 0.0
    # both slow with the load; light counts what its blade carries, taichi also the soil just ahead of it
    assert np.all(light.durations > 0) and np.all(t.durations >= light.durations - 1e-9)


def _data(path):
    data = json.loads((path / "fidelity.json").read_text(encoding="utf-8"))
    wall = data.pop("wall")
    return data, wall


def test_cli_writes_the_report_and_the_same_seed_gives_the_same_report(tmp_path, capsys):
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        argv = ["fidelity", "--policy", "snp", "random", "--scenario", "init", "--episodes", "1", "--seed", "2",
                "--max-actions", "2", "--arch", "cpu", "--out", str(out)]
        assert main(argv) == 0
        printed = capsys.readouterr().out
        assert sorted(p.name for p in out.iterdir()) == FILES  # no temporary file left behind
        for name_ in FILES:
            assert f"wrote: {out / name_}" in printed
        assert (out / "fidelity.md").read_text(encoding="utf-8").strip() in printed
        for png in FILES[2:]:
            assert (out / png).read_bytes()[:8] == PNG
        runs.append(_data(out))
    (a, wall), (b, _) = runs
    assert a == b  # the deterministic part
    assert set(wall) == {"closed_loop", "replay"}
    assert a["meta"]["policies"] == ["snp", "random"] and a["meta"]["max_actions"] == 2
    for key in ("same_actions", "reverse"):
        for policy in ("snp", "random"):
            (run,) = a[key][policy]["init"]["episodes"]
            s = run["summary"]
            assert s["reproduces"] and s["actions"] <= 2
            assert len(run["steps"]["rmse"]) == s["actions"] + 1
            assert s["final_rmse"] == run["steps"]["rmse"][-1]
            assert s["time_taichi"] == pytest.approx(sum(run["steps"]["action_time"]["taichi"]))
    same = a["same_actions"]["snp"]["init"]["episodes"][0]["summary"]
    assert same["same_start_initial_rmse"] == 0.0
    closed = a["closed_loop"]
    assert set(closed) == {"taichi", "light"}
    assert closed["taichi"]["snp"]["init"]["volume"]["mean"] == same["final_volume_taichi"]
    for r in a["rankings"]["all"].values():
        assert sorted(r["rankings"]["taichi"]) == ["random", "snp"]
        assert r["changed"] == (r["rankings"]["taichi"] != r["rankings"]["light"])


@pytest.mark.parametrize("argv, message", [
    (["--policy", "nobody"], "--policy"),
    (["--episodes", "0"], "--episodes"),
    (["--scenario", "moon"], "--scenario"),
])
def test_cli_refuses_bad_input_before_writing(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit):
        main(["fidelity", "--out", str(out), "--arch", "cpu", *argv])
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_cli_refuses_a_file_as_out(tmp_path, capsys):
    out = tmp_path / "file"
    out.write_text("x")
    with pytest.raises(SystemExit):
        main(["fidelity", "--out", str(out), "--episodes", "1", "--scenario", "init", "--policy", "snp"])
    assert "--out must be a folder" in capsys.readouterr().err
    assert out.read_text() == "x" and list(tmp_path.iterdir()) == [out]


def test_rankings_flag_a_changed_order():
    same = {"taichi": {"snp": {"volume": 0.1, "reward": 3.0}, "random": {"volume": 0.5, "reward": -1.0}},
            "light": {"snp": {"volume": 0.2, "reward": 1.0}, "random": {"volume": 0.9, "reward": -2.0}}}
    r = rankings(same, ["volume", "reward"])
    assert r["volume"] == {"rankings": {"taichi": ["snp", "random"], "light": ["snp", "random"]}, "changed": False}
    assert r["reward"]["changed"] is False and r["reward"]["rankings"]["light"] == ["snp", "random"]
    flipped = {"taichi": same["taichi"],
               "light": {"snp": {"volume": 0.9, "reward": -3.0}, "random": {"volume": 0.2, "reward": 1.0}}}
    r = rankings(flipped, ["volume", "reward"])
    assert r["volume"] == {"rankings": {"taichi": ["snp", "random"], "light": ["random", "snp"]}, "changed": True}
    assert r["reward"]["changed"] is True  # higher is better for the reward
    with pytest.raises(ValueError):
        rankings({"taichi": same["taichi"]}, ["volume"])


def test_physics_flag_prints_and_writes_the_suites_report(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["fidelity", "--physics", "--arch", "cpu", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["physics.json", "physics.md"]
    report = json.loads((out / "physics.json").read_text())  # strict JSON: no NaN
    assert (out / "physics.md").read_text().strip() == printed.split("wrote:")[0].strip()
    taichi = {c["name"]: c for c in report["checks"] if c["backend"] == "taichi"}
    assert taichi and all(c["pass"] is not False for c in taichi.values())
    sandbox = [c for c in report["checks"] if "sandbox" in c["name"]]
    assert all(c["pass"] is None for c in sandbox)  # no --shared: the real pile is skipped, with a note
