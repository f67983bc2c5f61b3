"""Evaluation on Ray (``agpnet_taichi.experiments.distributed``): the shards give the local run's episodes bit for bit,
whatever their number; bad addresses and a missing Ray give clear errors before anything runs."""

import json
import sys

import numpy as np
import pytest

from agpnet_taichi.experiments import reproduce
from agpnet_taichi.cli import main
from agpnet_taichi.env.dataset import write_dataset
from agpnet_taichi.experiments.distributed import Cluster
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.experiments.evaluate import evaluate, write_json
from agpnet_taichi.policies.checkpoint import load_checkpoint
from agpnet_taichi.ray_cluster import INSTALL_HINT, check_address, require_ray, shards
from agpnet_taichi.experiments.rollout import run_episodes

CONFIG = EnvConfig(max_actions=6)
EVAL = dict(policies=["snp", "random", "agpnet"], scenarios=["init", "edge"], episodes=5, seed=40, config=CONFIG,
            backend="light", sample=True)
RAY_EVAL = {**EVAL, "policies": ["snp", "agpnet"], "scenarios": ["init"], "episodes": 4}


@pytest.mark.parametrize("episodes, count", [(10, 3), (5, 5), (3, 8), (1, 1), (150, 16)])
def test_shards_cover_the_episodes_in_order(episodes, count):
    got = shards(episodes, count)
    assert len(got) == min(episodes, count) and all(n >= 1 for _, n in got)
    assert [k for first, n in got for k in range(first, first + n)] == list(range(episodes))
    assert max(n for _, n in got) - min(n for _, n in got) <= 1


@pytest.mark.parametrize("address", ["localhost", "10.0.0.1:port", "", "ray://", 6379, None])
def test_a_bad_address_names_what_is_accepted(address):
    with pytest.raises(ValueError, match="'auto' .* or HOST:PORT of a running cluster"):
        check_address(address)


def test_good_addresses():
    assert [check_address(a) for a in ("auto", "10.0.0.1:6379", "head-node:6379", "ray://head:10001")] == \
        ["auto", "10.0.0.1:6379", "head-node:6379", "ray://head:10001"]


def test_missing_ray_says_how_to_install_it(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(RuntimeError, match="optional extra") as err:
        require_ray()
    assert INSTALL_HINT in str(err.value)
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--policy", "snp", "--episodes", "1", "--backend", "light", "--ray"])
    assert exc.value.code == 2 and INSTALL_HINT in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [(["--workers", "2"], "--workers needs --ray"),
                                           (["--ray", "head"], "HOST:PORT"),
                                           (["--ray", "auto", "--workers", "0"], "--workers"),
                                           (["--ray", "127.0.0.1:1"], "no Ray cluster answers at 127.0.0.1:1")])
def test_bad_ray_flags_stop_before_anything_runs(tmp_path, capsys, args, message):
    if "127.0.0.1:1" in args:
        pytest.importorskip("ray", reason="Ray is the distributed extra: pip install -e '.[distributed]'")
    out = tmp_path / "e.json"
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--policy", "snp", "--episodes", "1", "--backend", "light", "--json", str(out), *args])
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not out.exists()


def test_episodes_do_not_depend_on_the_batch():
    """The premise of the shards: an episode's result depends on its seed alone, for a deterministic, a random
    and a sampled network policy."""
    full = evaluate(**EVAL, num_envs=5)
    for num_envs in (1, 2):
        assert evaluate(**EVAL, num_envs=num_envs).values == full.values
    later = evaluate(**{**EVAL, "episodes": 3, "seed": 42}, num_envs=3)  # episodes 2..4 alone
    assert all(later.values[p][s][m] == full.values[p][s][m][2:] for p in later.values for s in later.values[p]
               for m in later.values[p][s])


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray", reason="Ray is the distributed extra: pip install -e '.[distributed]'")
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.mark.parametrize("workers", [1, 2])
def test_evaluate_on_ray_equals_the_local_run(local_ray, workers, tmp_path):
    local = evaluate(**RAY_EVAL, record_maps=(0,))
    remote = evaluate(**RAY_EVAL, record_maps=(0,), ray="auto", workers=workers)
    assert remote.values == local.values and remote.table == local.table
    assert write_json(remote, tmp_path / "r.json").read_bytes() == write_json(local, tmp_path / "l.json").read_bytes()
    ep, ep_local = remote.episodes["snp"]["init"][0], local.episodes["snp"]["init"][0]
    assert np.array_equal(ep.maps, ep_local.maps) and np.array_equal(ep.observations, ep_local.observations)
    assert remote.episodes["snp"]["init"][1].observations.shape[0] == 0  # not recorded: no observations back


def test_cli_evaluate_ray_writes_the_local_json(local_ray, tmp_path, capsys):
    args = ["evaluate", "--policy", "random", "--scenario", "continuous", "--episodes", "3", "--seed", "7",
            "--backend", "light", "--max-actions", "4"]
    assert main([*args, "--json", str(tmp_path / "l.json")]) == 0
    assert main([*args, "--json", str(tmp_path / "r.json"), "--ray", "--workers", "2"]) == 0
    capsys.readouterr()
    assert json.loads((tmp_path / "r.json").read_text()) == json.loads((tmp_path / "l.json").read_text())


def test_reproduce_table_on_ray_equals_the_local_run(local_ray, tmp_path, one_torch_thread):
    """The dataset, a warm start's bc run, the rl+bc run it starts (after it) and the evaluations as Ray tasks:
    the same checkpoints (the tasks train on one thread, as this process) and the same table."""
    cfg = EnvConfig(max_actions=3)
    episodes = run_episodes("snp", "init", 2, seed=0, config=cfg, backend="light")
    data = str(write_dataset(tmp_path / "snp.npz", episodes, cfg))
    args = dict(algos=["bc", "rl+bc"], scenarios=["init"], episodes=2, dataset=data, bc_steps=5, rl_steps=8,
                warm_start=True, options={"backend": "light", "arch": "cpu", "max_actions": 3, "num_envs": 2,
                                          "num_steps": 4, "num_minibatches": 1, "update_epochs": 1})
    local = reproduce.reproduce_table(tmp_path / "local", **args)
    remote = reproduce.reproduce_table(tmp_path / "ray", **args, cluster=Cluster("auto", workers=2))
    assert remote.data.table == local.data.table and remote.data.values == local.data.values
    for run in ("runs/bc_start", "runs/bc", "runs/rl_bc"):
        digests = [load_checkpoint(tmp_path / side / run / "checkpoint.pt")[1]["sha256"] for side in ("local", "ray")]
        assert digests[0] == digests[1], run


def test_a_training_task_larger_than_every_machine_is_refused(local_ray, tmp_path):
    with pytest.raises(ValueError, match=r"train_cpus must be at most the CPUs of the cluster's largest machine \(2\)"):
        Cluster("auto", train_cpus=3).train([], [], "light", "ndarray", "cpu")


@pytest.mark.parametrize("field, value", [("workers", 0), ("train_cpus", -1), ("address", "nowhere")])
def test_a_bad_cluster_is_refused(field, value):
    with pytest.raises(ValueError, match=field.replace("address", "ray address")):
        Cluster(**{"address": "auto", field: value})


def test_train_cpus_needs_ray(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "table", "--out", str(tmp_path / "t"), "--backend", "light", "--train-cpus", "1"])
    assert exc.value.code == 2 and "--train-cpus needs --ray" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


# ---- PPO's rollout workers (policies.workers) --------------------------------------------------------------------
TRAIN = dict(algo="rl", total_steps=24, scenario=("init", "edge"), backend="light", num_envs=3, num_steps=4,
             num_minibatches=2, update_epochs=1, max_actions=3)
"""Three PPO updates of 12 env steps; three envs, so that two workers hold shards of 2 and 1."""


def _train_run(out, **kw):
    from agpnet_taichi.policies.train import TrainConfig, train

    summary = train(TrainConfig(out=str(out), **{**TRAIN, **kw}))
    return summary, load_checkpoint(out / "checkpoint.pt")[1]["sha256"]


def test_one_rollout_worker_equals_the_local_run(local_ray, tmp_path, one_torch_thread):
    assert _train_run(tmp_path / "w1", workers=1)[1] == _train_run(tmp_path / "local")[1]


def test_a_run_with_workers_resumes_as_if_it_had_not_stopped(local_ray, tmp_path, one_torch_thread):
    from agpnet_taichi.policies.train import TrainConfig, train

    straight = _train_run(tmp_path / "straight", workers=2)[1]
    config = TrainConfig(out=str(tmp_path / "stopped"), workers=2, **TRAIN)
    assert not train(config, stop_after=1)["complete"]
    assert train(config, resume=True)["complete"]
    assert load_checkpoint(tmp_path / "stopped" / "checkpoint.pt")[1]["sha256"] == straight


def test_a_killed_worker_is_restarted_and_the_run_says_so(local_ray, tmp_path, one_torch_thread, monkeypatch):
    from agpnet_taichi.policies import workers

    calls, collect = [], workers.RolloutPool.collect

    def kill_once(self, *args, **kwargs):
        calls.append(len(calls))
        if len(calls) == 2:  # the second update's rollout: worker 0 dies first
            local_ray.kill(self.actors[0])
        out = collect(self, *args, **kwargs)
        assert self.restarts == (1 if len(calls) >= 2 else 0)
        return out

    monkeypatch.setattr(workers.RolloutPool, "collect", kill_once)
    with pytest.warns(RuntimeWarning, match="rollout worker 0 .* died at update 2; restarted"):
        summary, _ = _train_run(tmp_path / "killed", workers=2)
    assert summary["complete"] and summary["metrics"]["restarts"] == 1


@pytest.mark.parametrize("args, message", [
    (["--algo", "bc", "--dataset", __file__, "--workers", "2"], "--workers: bc steps no env"),
    (["--algo", "rl", "--workers", "5"], "workers must be at most num_envs (2)"),
    (["--algo", "rl+res", "--workers", "2"], "residual reward peeks"),
    (["--algo", "rl", "--ray", "auto"], "--ray needs --workers"),
])
def test_bad_worker_flags_stop_before_anything_is_written(tmp_path, capsys, args, message):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["train", "--out", str(out), "--total-steps", "8", "--num-envs", "2", "--num-steps", "4",
              "--num-minibatches", "2", "--backend", "light", *args])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and message in err, err
    assert not out.exists()
