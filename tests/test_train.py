"""``agpnet train`` end to end on the light backend with tiny configs: bc, rl and rl+bc write a run folder whose
checkpoint evaluates; a stopped run resumed ends with the weights of an uninterrupted one; bad input is refused
before anything is written."""

import json

import pytest
import torch

from agpnet_taichi.cli import main
from agpnet_taichi.dataset import write_dataset
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.policies.checkpoint import load_checkpoint
from agpnet_taichi.rollout import run_episodes

MAX_ACTIONS = 4
CFG = EnvConfig(max_actions=MAX_ACTIONS)
LIGHT = ["--backend", "light", "--arch", "cpu", "--max-actions", str(MAX_ACTIONS)]
RL = ["--num-envs", "2", "--num-steps", "4", "--num-minibatches", "2", "--update-epochs", "1", *LIGHT]
"""One PPO update is 8 env steps."""


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    episodes = run_episodes("snp", "init", 2, seed=0, config=CFG, backend="light", arch="cpu")
    episodes += run_episodes("snp", "edge", 2, seed=100, config=CFG, backend="light", arch="cpu")
    return str(write_dataset(tmp_path_factory.mktemp("train") / "snp.npz", episodes, CFG))


def _train(out, algo, steps, *extra):
    return main(["train", "--algo", algo, "--total-steps", str(steps), "--out", str(out), *extra])


def _digests(out):
    files = ["checkpoint.pt"] + (["value.pt"] if (out / "value.pt").exists() else [])
    return [load_checkpoint(out / f)[1]["sha256"] for f in files]


def _check_run(out, algo, tags):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    config = json.loads((out / "config.json").read_text())
    assert config["train"]["algo"] == algo and config["env"]["max_actions"] == MAX_ACTIONS
    assert ("ppo" in config) == (algo != "bc")
    net, meta = load_checkpoint(out / "checkpoint.pt", CFG)
    assert meta["user"]["algo"] == algo and meta["user"]["complete"]
    assert (out / "training_state.pt").is_file()
    events = list((out / "tb").glob("events.out.tfevents.*"))
    assert events
    acc = EventAccumulator(str(out / "tb"))
    acc.Reload()
    assert set(tags) <= set(acc.Tags()["scalars"]), acc.Tags()["scalars"]
    assert main(["evaluate", "--policy", str(out / "checkpoint.pt"), "--scenario", "init", "--episodes", "1",
                 *LIGHT]) == 0


def test_train_bc_end_to_end(tmp_path, dataset, capsys):
    out = tmp_path / "bc"
    assert _train(out, "bc", 4, "--dataset", dataset, "--batch-size", "8", "--holdout", "0.25",
                  "--checkpoint-every", "2", *LIGHT) == 0
    assert "update 4 of 4, complete" in capsys.readouterr().out
    _check_run(out, "bc", ["losses/bc_loss", "charts/learning_rate", "eval/p_within1", "eval/s_exact"])
    assert not (out / "value.pt").exists()


def test_train_rl_end_to_end(tmp_path):
    out = tmp_path / "rl"
    assert _train(out, "rl", 16, *RL) == 0
    _check_run(out, "rl", ["charts/learning_rate", "losses/value_loss", "losses/policy_loss", "losses/entropy",
                           "losses/approx_kl", "losses/clipfrac", "losses/explained_variance", "charts/SPS"])
    net, _ = load_checkpoint(out / "checkpoint.pt")
    assert net.norm == "group"
    load_checkpoint(out / "value.pt", CFG)


def test_train_rl_bc_end_to_end(tmp_path, dataset):
    out = tmp_path / "rlbc"
    assert _train(out, "rl+bc", 8, "--dataset", dataset, "--bc-coef", "0.5", *RL) == 0
    _check_run(out, "rl+bc", ["losses/bc_loss", "losses/policy_loss", "charts/SPS"])


@pytest.mark.parametrize("algo", ["rl", "bc"])
def test_resume_matches_an_uninterrupted_run(tmp_path, dataset, algo):
    extra = (["--dataset", dataset, "--batch-size", "4", *LIGHT] if algo == "bc" else RL) + ["--checkpoint-every", "3"]
    steps = 6 if algo == "bc" else 32  # bc: 6 gradient steps; rl: 4 updates
    half = "3" if algo == "bc" else "2"
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert _train(straight, algo, steps, *extra) == 0
    assert _train(resumed, algo, steps, *extra, "--stop-after", half) == 0
    state = torch.load(resumed / "training_state.pt", weights_only=False)
    assert state["update"] == int(half) and not load_checkpoint(resumed / "checkpoint.pt")[1]["user"]["complete"]
    assert _digests(resumed) != _digests(straight)
    assert _train(resumed, algo, steps, *extra, "--resume") == 0
    assert _digests(resumed) == _digests(straight)
    # resuming a finished run does nothing
    assert _train(resumed, algo, steps, *extra, "--resume") == 0
    assert _digests(resumed) == _digests(straight)


@pytest.mark.parametrize("args, message", [
    (["--algo", "ppo", "--total-steps", "8"], "algo must be one of"),
    (["--algo", "bc", "--total-steps", "8"], "--dataset is required"),
    (["--algo", "rl+bc", "--total-steps", "8"], "--dataset is required"),
    (["--algo", "bc", "--total-steps", "8", "--dataset", "missing.npz"], "no such file"),
    (["--algo", "rl", "--total-steps", "0"], "total_steps must be an integer >= 1"),
    (["--algo", "rl", "--total-steps", "4"], "total_steps must be at least one batch"),
    (["--algo", "rl", "--total-steps", "8", "--lambda-sigma", "9"], "lambda_sigma"),
    (["--algo", "rl", "--total-steps", "8", "--resume"], "holds no run to resume"),
])
def test_bad_input_is_refused_before_anything_is_written(tmp_path, capsys, args, message):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["train", "--out", str(out), *args, *RL])
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not out.exists()


def test_an_existing_run_is_not_overwritten_and_resume_needs_the_same_config(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out, "rl", 8, *RL) == 0
    before = (out / "config.json").read_text(), _digests(out)
    for extra, message in (([], "already holds a run"), (["--resume", "--seed", "1"], "another config")):
        with pytest.raises(SystemExit):
            _train(out, "rl", 8, *RL, *extra)
        assert message in capsys.readouterr().err
    assert ((out / "config.json").read_text(), _digests(out)) == before
    (tmp_path / "file").write_text("x")
    with pytest.raises(SystemExit):
        _train(tmp_path / "file", "rl", 8, *RL)
    assert "must be a folder" in capsys.readouterr().err
