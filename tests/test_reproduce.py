"""``agpnet reproduce table`` and ``ablations`` end to end on the light backend with tiny budgets: the tables hold
every requested policy and scenario with the numbers an independent ``evaluate`` gives; a rerun retrains and
re-evaluates nothing; a stopped run is continued; a folder with another config and bad input are refused before
anything is written; the ablations share identical runs between tables and report invalid values as not run."""

import csv
import hashlib
import json
from pathlib import Path

import pytest
from agpnet_taichi.policies.checkpoint import load_checkpoint

from agpnet_taichi.experiments import reproduce
from agpnet_taichi.cli import main
from agpnet_taichi.env.dataset import write_dataset
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.experiments.evaluate import evaluate, paired, read_json
from agpnet_taichi.experiments.rollout import run_episodes

pytestmark = pytest.mark.usefixtures("one_torch_thread")

MAX_ACTIONS = 3
CFG = EnvConfig(max_actions=MAX_ACTIONS)
OPTIONS = {"backend": "light", "arch": "cpu", "max_actions": MAX_ACTIONS, "num_envs": 2, "num_steps": 4,
           "num_minibatches": 1, "update_epochs": 1}
"""One PPO update of 8 env steps."""
BUDGET = {"bc_steps": 5, "rl_steps": 8}
SCENARIOS = ["init", "edge"]
ALGOS = ["bc", "rl", "rl+bc+cl"]


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    episodes = run_episodes("snp", "init", 2, seed=0, config=CFG, backend="light", arch="cpu")
    episodes += run_episodes("snp", "edge", 2, seed=100, config=CFG, backend="light", arch="cpu")
    return str(write_dataset(tmp_path_factory.mktemp("reproduce") / "snp.npz", episodes, CFG))


def _table(out, data, **kw):
    args = {"algos": ALGOS, "scenarios": SCENARIOS, "episodes": 2, "dataset": data, **BUDGET, "options": OPTIONS}
    return reproduce.reproduce_table(out, **{**args, **kw})


@pytest.fixture(scope="module")
def table(tmp_path_factory, dataset):
    out = tmp_path_factory.mktemp("table")
    return out, _table(out, dataset)


def test_table_files_hold_every_policy_and_scenario(table):
    out, report = table
    names = ["snp", *ALGOS]
    data = json.loads((out / "table1.json").read_text())
    assert [k for k in data if k not in ("meta", "episodes")] == names and list(data["episodes"]) == names
    assert data["meta"]["policies"] == names and data["meta"]["scenarios"] == SCENARIOS
    assert data["meta"]["seed"] == 5000 and data["meta"]["episodes"] == 2 and data["meta"]["backend"] == "light"
    for name in names:
        assert list(data[name]) == SCENARIOS
        for scenario in SCENARIOS:
            assert set(data[name][scenario]) == {"volume", "height", "time", "reward", "done_rate"}
    with open(out / "table1.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(names) * len(SCENARIOS) * 5
    assert {(r["policy"], r["scenario"]) for r in rows} == {(n, s) for n in names for s in SCENARIOS}
    md = (out / "table1.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| scenario | metric |"))
    assert header == "| scenario | metric | SnP | BC | RL | RL+BC+CL |"
    for scenario in SCENARIOS:
        assert f"**{scenario}**" in md
    assert report.markdown in md and header in report.markdown
    for algo in ALGOS:
        config = json.loads((out / "runs" / algo.replace("+", "_") / "config.json").read_text())
        assert config["train"]["algo"] == algo
        assert config["train"]["total_steps"] == (5 if algo == "bc" else 8)


def test_table_numbers_equal_an_independent_evaluate(table):
    out, _ = table
    data = json.loads((out / "table1.json").read_text())
    for name in ["snp", *ALGOS]:
        policy = "snp" if name == "snp" else str(out / "runs" / name.replace("+", "_") / "checkpoint.pt")
        ev = evaluate([policy], SCENARIOS, 2, seed=5000, config=CFG, backend="light", arch="cpu")
        assert data[name] == ev.table[policy], name
        assert data["episodes"][name] == ev.values[policy], name
    # so the columns pair with SnP episode by episode
    assert set(paired([read_json(out / "table1.json")], "snp")) == set(ALGOS)


def test_rerun_retrains_and_reevaluates_nothing(table, dataset, monkeypatch):
    out, _ = table
    files = [out / "runs" / a.replace("+", "_") / f for a in ALGOS for f in ("checkpoint.pt", "training_state.pt")]
    before = {f: (f.stat().st_mtime_ns, _sha(f)) for f in files}
    table_json = (out / "table1.json").read_text()

    def refuse(*args, **kw):
        raise AssertionError("evaluated again")

    monkeypatch.setattr("agpnet_taichi.experiments.evaluate.evaluate", refuse)
    monkeypatch.setattr(reproduce, "evaluate", refuse)  # reproduce imports it at its top
    report = _table(out, dataset)
    assert {f: (f.stat().st_mtime_ns, _sha(f)) for f in files} == before
    assert (out / "table1.json").read_text() == table_json
    assert {k: v for k, v in json.loads(table_json).items() if k not in ("meta", "episodes")} == report.data.table
    assert json.loads(table_json)["episodes"] == report.data.values  # read back from the cache


def test_stopped_run_is_continued(tmp_path, table, dataset):
    from agpnet_taichi.policies.train import train

    plan = reproduce.plan_table(tmp_path, algos=["bc"], scenarios=["init"], episodes=1, dataset=dataset, **BUDGET,
                                options=OPTIONS)
    (run,) = plan.runs
    assert not train(run.config, stop_after=2)["complete"]
    reproduce.run_table(plan)
    _, meta = load_checkpoint(run.checkpoint)
    assert meta["user"]["update"] == 5 and meta["user"]["complete"]
    straight = load_checkpoint(table[0] / "runs" / "bc" / "checkpoint.pt")[1]
    assert meta["sha256"] == straight["sha256"]  # the same weights as the uninterrupted run
    # a run killed before its first checkpoint (config.json only) is trained from the start
    for name in ("checkpoint.pt", "training_state.pt"):
        (run.checkpoint.parent / name).unlink()
    reproduce.run_table(plan)
    assert load_checkpoint(run.checkpoint)[1]["sha256"] == straight["sha256"]


def test_another_config_in_a_run_folder_is_refused_before_writing(table, dataset):
    out, _ = table
    ckpt, table_json = out / "runs" / "bc" / "checkpoint.pt", out / "table1.json"
    before = (_sha(ckpt), table_json.stat().st_mtime_ns)
    with pytest.raises(ValueError, match=r"run folder .*bc holds a run with another config \(train\.total_steps"):
        _table(out, dataset, bc_steps=6)
    assert (_sha(ckpt), table_json.stat().st_mtime_ns) == before


@pytest.mark.parametrize("kw, message", [
    ({"algos": ["ppo"]}, "algos must be one or more distinct names"),
    ({"algos": ["bc", "bc"]}, "algos must be one or more distinct names"),
    ({"bc_steps": 0}, "bc_steps must be an integer >= 1"),
    ({"rl_steps": 4}, "total_steps must be at least one batch"),
    ({"episodes": 0}, "episodes must be an integer >= 1"),
    ({"scenarios": ["moon"]}, "scenarios must be one or more distinct names"),
    ({"options": {**OPTIONS, "learning": 1}}, "unknown"),
    ({"options": {**OPTIONS, "backend": "gpu"}}, "backend must be one of"),
    ({"options": {**OPTIONS, "lambda_sigma": 9}}, "lambda_sigma must be a number in"),
    ({"data": "missing.npz"}, "no such file"),
    ({"data": None, "seed_eval": 0}, "seed_eval: the evaluation episodes"),
    ({"options": {k: v for k, v in OPTIONS.items() if k != "max_actions"}},  # rl: EnvConfig()'s 40, data: 3
     r"ran under another EnvConfig than the runs train and are evaluated on \(max_actions"),
])
def test_bad_table_input_is_refused_before_writing(tmp_path, dataset, kw, message):
    out = tmp_path / "new"
    with pytest.raises(ValueError, match=message):
        _table(out, **{"data": dataset, **kw})
    assert not out.exists()


def test_out_that_is_a_file_is_refused(tmp_path, dataset, capsys):
    out = tmp_path / "file"
    out.write_text("x")
    with pytest.raises(ValueError, match="out must be a folder"):
        _table(out, dataset)
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "table", "--out", str(out), "--backend", "light"])
    assert exc.value.code == 2 and "out must be a folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["reproduce", "ablations", "--out", str(tmp_path / "a"), "--rl-steps", "0"])
    assert out.read_text() == "x" and not (tmp_path / "a").exists()


@pytest.mark.parametrize("kw, message", [
    ({"algo": "ppo"}, "algo must be one of"),
    ({"tables": ["nets"]}, "tables must be one or more distinct names"),
    ({"lambdas": [5]}, "lambda_sigma must be a number in"),
    ({"networks": [("yolo", "vgg")]}, "networks must be"),
    ({"downsample": [1.5]}, "downsample values must be integers"),
])
def test_bad_ablation_input_is_refused_before_writing(tmp_path, kw, message):
    out = tmp_path / "new"
    with pytest.raises(ValueError, match=message):
        reproduce.reproduce_ablations(out, **{"tables": ["gaussian"], "episodes": 1, **BUDGET, "options": OPTIONS,
                                              **kw})
    assert not out.exists()


def test_ablations_share_runs_and_report_invalid_values(tmp_path):
    report = reproduce.reproduce_ablations(tmp_path, tables=["downsample", "gaussian"], downsample=[3, 7],
                                           lambdas=[2, 3], scenarios=["init"], episodes=2, dataset_episodes=1,
                                           **BUDGET, options=OPTIONS)
    data = json.loads((tmp_path / "ablations.json").read_text())
    assert data == report.data and list(data["tables"]) == ["downsample", "gaussian"]
    down, gauss = data["tables"]["downsample"], data["tables"]["gaussian"]
    assert [c["label"] for c in down] == ["2^3", "2^7"] and [c["label"] for c in gauss] == ["2", "3"]
    assert down[1]["status"] == "not run" and "downsample_log2" in down[1]["reason"]
    assert down[0]["status"] == "ok" and down[0]["state_size"] == [24, 24]
    # 2^3 with lambda 3 is the gaussian table's lambda-3 cell: one run
    assert down[0]["run"] == gauss[1]["run"] != gauss[0]["run"]
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == sorted(
        {c["run"].split("/")[-1] for c in (down[0], *gauss)})
    assert json.loads((tmp_path / "runs" / gauss[0]["run"].split("/")[-1] / "config.json").read_text())[
        "train"]["lambda_sigma"] == 2.0
    net, _ = load_checkpoint(down[0]["checkpoint"])
    assert down[0]["policy_params"] == sum(p.numel() for p in net.parameters())
    env = data["meta"]["train"]
    assert all(t["algo"] == "rl+bc+cl" and t["dataset"].endswith("snp_dataset_ds3.npz") for t in env.values())
    for c in gauss:
        assert c["status"] == "ok" and list(c["results"]) == ["init"]
        ev = evaluate([c["checkpoint"]], ["init"], 2, seed=5000, config=CFG, backend="light", arch="cpu")
        for metric in reproduce.ABLATION_METRICS:
            assert c["results"]["init"][metric] == ev.table[c["checkpoint"]]["init"][metric]
    md = (tmp_path / "ablations.md").read_text()
    assert md == report.markdown
    assert "| | 2^3 | 2^7 |" in md and "| | 2 | 3 |" in md and "not run" in md
    assert "params in policy net" in md and "total reward ↑, init" in md


def test_pooled_equals_the_stats_of_all_episodes():
    import numpy as np

    a, b = np.array([1.0, 2.0, 4.0]), np.array([0.5, 3.0, 3.5])
    got = reproduce.pooled({"x": {"mean": a.mean(), "std": a.std()}, "y": {"mean": b.mean(), "std": b.std()}})
    both = np.concatenate([a, b])
    assert got["mean"] == pytest.approx(both.mean()) and got["std"] == pytest.approx(both.std())


def test_cli_table_reuses_the_runs_and_prints_the_table(table, dataset, capsys):
    out, _ = table
    ckpt = out / "runs" / "rl_bc_cl" / "checkpoint.pt"
    before = _sha(ckpt)
    assert main(["reproduce", "table", "--out", str(out), "--algos", *ALGOS, "--scenario", *SCENARIOS,
                 "--episodes", "2", "--dataset", dataset, "--bc-steps", "5", "--rl-steps", "8", "--num-envs", "2",
                 "--num-steps", "4", "--num-minibatches", "1", "--update-epochs", "1", "--backend", "light",
                 "--arch", "cpu", "--max-actions", str(MAX_ACTIONS)]) == 0
    printed = capsys.readouterr().out
    assert "| scenario | metric | SnP | BC | RL | RL+BC+CL |" in printed
    assert f"wrote: {out / 'table1.json'}" in printed and _sha(ckpt) == before


def test_plans_check_every_run_and_write_nothing(tmp_path):
    from agpnet_taichi.policies.train import ALGOS as ALL

    out = tmp_path / "new"
    plan = reproduce.plan_table(out, dataset=None, **BUDGET, options=OPTIONS)  # the dataset is yet to collect
    assert [r.config.algo for r in plan.runs] == list(ALL) and plan.data.path == out / "snp_dataset.npz"
    assert {r.config.dataset for r in plan.runs if "bc" in r.config.algo} == {str(out / "snp_dataset.npz")}
    plan = reproduce.plan_ablations(out, **BUDGET, options=OPTIONS)
    cells = [c for c in plan.cells if c.run is not None]
    assert len(plan.cells) == len(cells) == 12
    assert len({c.run.name for c in cells}) == 10  # the default cell of the three tables is one run
    assert [d.path.name for d in plan.data] == [f"snp_dataset_ds{n}.npz" for n in (1, 2, 3, 4)]
    assert not out.exists()


def test_no_outside_mask_reaches_every_run(tmp_path, dataset, monkeypatch):
    plan = reproduce.plan_table(tmp_path / "t", dataset=dataset, **BUDGET, options={**OPTIONS, "outside_mask": False})
    assert {r.config.outside_mask for r in plan.runs} == {False}
    assert {r.config.outside_mask for r in reproduce.plan_table(tmp_path / "t", dataset=dataset, **BUDGET,
                                                                options=OPTIONS).runs} == {True}
    seen = []
    monkeypatch.setattr(reproduce, "run_table",
                        lambda plan, progress, cluster: seen.append(plan) or reproduce.Report(None, ""))
    assert main(["reproduce", "table", "--out", str(tmp_path / "c"), "--no-outside-mask", "--dataset", dataset,
                 "--backend", "light", "--arch", "cpu", "--max-actions", str(MAX_ACTIONS)]) == 0
    assert {r.config.outside_mask for r in seen[0].runs} == {False} and not (tmp_path / "c").exists()


def test_warm_start_trains_one_bc_run_first_and_starts_the_rl_algos_with_bc_from_it(tmp_path, dataset, monkeypatch):
    import torch

    report = _table(tmp_path, dataset, algos=["bc", "rl", "rl+bc"], warm_start=True)
    start = tmp_path / "runs" / reproduce.PRETRAIN_FOLDER
    stored = json.loads((start / "config.json").read_text())["train"]
    assert stored["algo"] == "bc" and stored["norm"] == "group" and stored["total_steps"] == BUDGET["bc_steps"]
    train = report.data.meta["train"]
    assert train["rl+bc"]["init"] == str(start / "checkpoint.pt") and train["rl"]["init"] is None
    assert train["bc"]["init"] is None and report.data.meta["warm_start"] is True
    assert "warm start" in (tmp_path / "table1.md").read_text()
    assert list(report.data.table) == ["snp", "bc", "rl", "rl+bc"]  # the bc start is no column
    # the rl+bc run began from the bc start's weights: one update of 8 steps moves them little
    bc_start, _ = load_checkpoint(start / "checkpoint.pt")
    fresh = reproduce.plan_table(tmp_path / "scratch", algos=["rl+bc"], dataset=dataset, **BUDGET, options=OPTIONS)
    scratch, _ = load_checkpoint(reproduce.train_run(fresh.runs[0]))
    tuned, _ = load_checkpoint(tmp_path / "runs" / "rl_bc" / "checkpoint.pt")

    def distance(a, b):
        return sum(float((x - y).abs().sum()) for x, y in zip(a.state_dict().values(), b.state_dict().values())
                   if torch.is_floating_point(x))

    assert distance(tuned, bc_start) < distance(scratch, bc_start) / 10
    # a rerun trains nothing, the bc start included
    before = {p: _sha(p) for p in (start / "checkpoint.pt", tmp_path / "runs" / "rl_bc" / "checkpoint.pt")}
    _table(tmp_path, dataset, algos=["bc", "rl", "rl+bc"], warm_start=True)
    assert {p: _sha(p) for p in before} == before
    # the ablations: one bc start per (down-sampling, policy net, lambda), shared by the value nets
    plan = reproduce.plan_ablations(tmp_path / "abl", tables=["networks"], **BUDGET, options=OPTIONS, warm_start=True)
    starts = {c.label: Path(c.run.pretrain.config.out).name for c in plan.cells}
    assert starts["P=Y, V=r"] == starts["P=Y, V=Y"] != starts["P=r, V=r"] == starts["P=r, V=Y"]
    assert {c.run.config.init for c in plan.cells} == {str(Path(c.run.pretrain.checkpoint)) for c in plan.cells}
    # an algo without bc has nothing to start from: the plan says so
    assert not reproduce.plan_ablations(tmp_path / "abl", algo="rl", tables=["gaussian"], **BUDGET, options=OPTIONS,
                                        warm_start=True).warm_start
    with pytest.raises(ValueError, match="warm_start must be True or False"):
        reproduce.plan_table(tmp_path / "bad", dataset=dataset, **BUDGET, options=OPTIONS, warm_start="yes")
    seen = []
    monkeypatch.setattr(reproduce, "run_ablations",
                        lambda plan, progress, cluster: seen.append(plan) or reproduce.Report(None, ""))
    assert main(["reproduce", "ablations", "--out", str(tmp_path / "c"), "--warm-start", "--backend", "light",
                 "--arch", "cpu", "--max-actions", str(MAX_ACTIONS)]) == 0
    assert seen[0].warm_start and all(c.run.pretrain is not None for c in seen[0].cells if c.run is not None)


def test_warm_lr_bc_coef_and_several_training_scenarios_reach_the_runs_they_name(tmp_path, dataset, monkeypatch):
    plan = reproduce.plan_table(tmp_path / "t", algos=["bc", "rl", "rl+bc"], dataset=dataset, **BUDGET,
                                options={**OPTIONS, "bc_coef": 0.1, "scenario": ("edge", "init")}, warm_start=True,
                                warm_lr=1e-4)
    runs = {r.name: r for r in plan.runs}
    assert runs["rl+bc"].config.lr == 1e-4 and runs["rl+bc"].config.bc_coef == 0.1
    assert runs["rl+bc"].pretrain.config.lr is None  # the bc start keeps bc's learning rate
    assert runs["rl"].config.lr is None and runs["bc"].config.lr is None  # rl from scratch keeps rl's
    assert {r.config.scenario for r in plan.runs} == {("edge", "init")}
    with pytest.raises(ValueError, match="warm_lr .* needs warm_start=True"):
        reproduce.plan_table(tmp_path / "bad", dataset=dataset, **BUDGET, options=OPTIONS, warm_lr=1e-4)
    for bad in (0, -1e-4, float("nan"), True, "1e-4"):
        with pytest.raises(ValueError, match="warm_lr must be None or a finite number > 0"):
            reproduce.plan_table(tmp_path / "bad", dataset=dataset, **BUDGET, options=OPTIONS, warm_start=True,
                                 warm_lr=bad)
    assert not (tmp_path / "bad").exists()
    seen = []
    monkeypatch.setattr(reproduce, "run_table",
                        lambda plan, progress, cluster: seen.append(plan) or reproduce.Report(None, ""))
    assert main(["reproduce", "table", "--out", str(tmp_path / "c"), "--dataset", dataset, "--backend", "light",
                 "--arch", "cpu", "--max-actions", str(MAX_ACTIONS), "--algos", "rl", "rl+bc+cl", "--warm-start",
                 "--warm-lr", "1e-4", "--bc-coef", "0.1", "--scenario-train", "edge", "init", "continuous"]) == 0
    runs = {r.name: r.config for r in seen[0].runs}
    assert runs["rl+bc+cl"].lr == 1e-4 and runs["rl+bc+cl"].bc_coef == 0.1 and runs["rl"].lr is None
    assert runs["rl"].scenario == runs["rl+bc+cl"].scenario == ("edge", "init", "continuous")
    assert main(["reproduce", "table", "--out", str(tmp_path / "c"), "--dataset", dataset, "--backend", "light",
                 "--arch", "cpu", "--max-actions", str(MAX_ACTIONS), "--algos", "rl"]) == 0
    assert seen[1].runs[0].config.scenario == "random"
    assert not (tmp_path / "c").exists()
