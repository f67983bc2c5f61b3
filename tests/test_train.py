"""``agpnet train`` end to end on the light backend with tiny configs: every algo (bc, rl and their hybrids with bc,
cl and res) writes a run folder whose checkpoint evaluates; a stopped run resumed ends with the weights of an
uninterrupted one (every hybrid, an rl+bc fine-tuning from --init, and rl on the Taichi backend); the CURL flags
reach the CURL built; bad input is refused before anything is written."""

import json

import pytest
import torch

from agpnet_taichi.cli import main
from agpnet_taichi.env.dataset import write_dataset
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.policies.checkpoint import load_checkpoint
from agpnet_taichi.experiments.rollout import run_episodes

MAX_ACTIONS = 4
CFG = EnvConfig(max_actions=MAX_ACTIONS)
LIGHT = ["--backend", "light", "--arch", "cpu", "--max-actions", str(MAX_ACTIONS)]
RL = ["--num-envs", "2", "--num-steps", "4", "--num-minibatches", "2", "--update-epochs", "1", *LIGHT]
"""One PPO update is 8 env steps."""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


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
    assert ("ppo" in config) == algo.startswith("rl")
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


@pytest.mark.parametrize("algo", ["bc+cl", "rl+bc+cl", "rl+bc+cl+res", "rl+bc+res", "rl+cl", "rl+res"])
def test_hybrid_end_to_end(tmp_path, dataset, algo):
    out, rl = tmp_path / "run", algo.startswith("rl")
    extra = list(RL) if rl else ["--batch-size", "8", "--holdout", "0.25", *LIGHT]
    extra += ["--dataset", dataset] if "bc" in algo else []
    extra += ["--cl-every", "2", "--cl-coef", "0.5"] if "cl" in algo else []
    assert _train(out, algo, 16 if rl else 4, *extra) == 0  # rl: 2 updates, cl at the first; bc: 4 steps
    tags = ["losses/policy_loss", "charts/SPS"] if rl else ["losses/bc_loss", "eval/p_within1"]
    tags += ["losses/bc_loss"] if "bc" in algo else []
    tags += ["losses/curl_loss"] if "cl" in algo else []
    tags += ["charts/env_reward", "charts/expert_reward", "charts/episodic_return"] if "res" in algo else []
    _check_run(out, algo, tags)
    state = torch.load(out / "training_state.pt", weights_only=False)
    assert (state["curl"] is not None) == ("cl" in algo)
    if "cl" in algo:
        assert {"W", "projection.0.weight", "key_encoder.embed.0.weight", "key_projection.0.weight"} <= set(
            state["curl"]["module"])
    assert (out / "value.pt").exists() == rl


TAICHI = ["--backend", "taichi", "--arch", "cpu"]


@pytest.mark.parametrize("algo, flags", [
    ("rl", []), ("bc", []), ("bc+cl", []), ("rl+cl", []), ("rl+res", []), ("rl+bc+cl", []), ("rl+bc+res", []),
    ("rl+bc+cl+res", ["--cl-scope", "encoder", "--cl-pad", "1", "--cl-noise", "0.05", "--cl-momentum", "0.9"]),
    ("rl+bc", ["--init"]),
    ("rl", TAICHI),
], ids=["rl", "bc", "bc+cl", "rl+cl", "rl+res", "rl+bc+cl", "rl+bc+res", "rl+bc+cl+res-flags", "rl+bc-init",
        "rl-taichi"])
def test_resume_matches_an_uninterrupted_run(tmp_path, dataset, algo, flags):
    bc, taichi = not algo.startswith("rl"), flags == TAICHI
    extra = (["--dataset", dataset, "--batch-size", "4", *LIGHT] if bc else RL) + ["--checkpoint-every", "3"]
    extra += ["--dataset", dataset] if "bc" in algo and not bc else []
    extra += ["--cl-every", "2"] if "cl" in algo else []  # CL at updates 1, 3, (5): one of them after the resume
    if flags == ["--init"]:  # from a bc policy with group norms, as DAgger's fine-tuning
        init = tmp_path / "init"
        assert _train(init, "bc", 2, "--dataset", dataset, "--norm", "group", "--batch-size", "8", "--holdout", "0",
                      *LIGHT) == 0
        flags = ["--init", str(init / "checkpoint.pt")]
    extra += flags  # taichi: the later --backend and --arch win over RL's light ones
    steps = 6 if bc else 16 if taichi else 32  # bc: 6 gradient steps; rl: 4 updates (taichi: 2)
    half = "3" if bc else "1" if taichi else "2"
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert _train(straight, algo, steps, *extra) == 0
    assert json.loads((straight / "config.json").read_text())["train"]["backend"] == ("taichi" if taichi else "light")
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
    (["--algo", "rl+cl", "--total-steps", "8", "--cl-every", "0"], "cl_every must be None or an integer >= 1"),
    (["--algo", "rl+cl", "--total-steps", "8", "--cl-coef", "-1"], "cl_coef must be None or a finite number > 0"),
    (["--algo", "rl", "--total-steps", "8", "--cl-every", "2"], "only used by the algos with +cl"),
    (["--algo", "rl+res", "--total-steps", "8", "--cl-coef", "2"], "only used by the algos with +cl"),
    (["--algo", "rl", "--total-steps", "8", "--cl-scope", "encoder"], "--cl-scope: only used by the algos with +cl"),
    (["--algo", "rl+bc", "--total-steps", "8", "--cl-pad", "0", "--cl-noise", "0.1"],
     "--cl-pad, --cl-noise: only used by the algos with +cl"),
    (["--algo", "rl+res", "--total-steps", "8", "--cl-momentum", "0.9"], "only used by the algos with +cl"),
    (["--algo", "rl+cl", "--total-steps", "8", "--cl-scope", "stack"], "invalid choice: 'stack'"),
    (["--algo", "rl+cl", "--total-steps", "8", "--cl-pad", "-1"], "cl_pad must be None or an integer in [0, 64]"),
    (["--algo", "rl+cl", "--total-steps", "8", "--cl-noise", "2"], "cl_noise must be None or a number in [0, 1]"),
    (["--algo", "rl+cl", "--total-steps", "8", "--cl-noise", "nan"], "cl_noise must be None or a number in [0, 1]"),
    (["--algo", "rl+cl", "--total-steps", "8", "--cl-momentum", "1"], "cl_momentum must be None or a number in [0, 1)"),
    (["--algo", "bc+cl", "--total-steps", "8", "--batch-size", "1"], "+cl needs batches of at least 2"),
    (["--algo", "rl+bc+cl", "--total-steps", "8"], "--dataset is required"),
    (["--algo", "rl+res", "--total-steps", "8", "--dataset", "x.npz"], "--dataset is only used by the algos with bc"),
    (["--algo", "rl+res+cl", "--total-steps", "8"], "algo must be one of"),
    (["--algo", "rl", "--total-steps", "8", "--scenario", "init", "edge", "continuous"],
     "scenario names at most num_envs (2) scenarios"),
    (["--algo", "rl", "--total-steps", "8", "--scenario", "init", "dune"], "invalid choice: 'dune'"),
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


def test_cl_flags_build_the_curl_and_are_stored(tmp_path, dataset):
    from agpnet_taichi.policies.train import TrainConfig, _build_nets, check_config

    out = tmp_path / "run"
    assert _train(out, "bc+cl", 2, "--dataset", dataset, "--batch-size", "8", "--holdout", "0", "--cl-scope",
                  "encoder", "--cl-pad", "1", "--cl-noise", "0.05", "--cl-momentum", "0.9", *LIGHT) == 0
    train = json.loads((out / "config.json").read_text())["train"]
    assert (train["cl_scope"], train["cl_pad"], train["cl_noise"], train["cl_momentum"]) == ("encoder", 1, 0.05, 0.9)
    given = TrainConfig(algo="bc+cl", out=str(tmp_path / "x"), total_steps=2, dataset=dataset, cl_scope="encoder",
                        cl_pad=1, cl_noise=0.05, cl_momentum=0.9)
    default = TrainConfig(algo="bc+cl", out=str(tmp_path / "y"), total_steps=2, dataset=dataset)
    for config, want in ((given, ("encoder", 1, 0.05, 0.9)), (default, ("embedding", 2, 0.0, 0.95))):
        _, _, curl = _build_nets(config, check_config(config).env_config)
        assert (curl.scope, curl.augment.pad, curl.augment.height_noise, curl.momentum) == want
    assert (default.cl_scope, default.cl_pad, default.cl_noise, default.cl_momentum) == (None,) * 4


def test_outside_mask_is_on_by_default_and_stored(tmp_path):
    for flags, want in (([], True), (["--no-outside-mask"], False)):
        out = tmp_path / f"rl{want}"
        assert _train(out, "rl", 8, *RL, *flags) == 0
        assert json.loads((out / "config.json").read_text())["train"]["outside_mask"] is want
        net, meta = load_checkpoint(out / "checkpoint.pt", CFG)
        assert net.outside_mask is want and meta["kwargs"]["outside_mask"] is want


def test_expert_labels_the_outside_mask_forbids_are_refused_before_writing(tmp_path, capsys):
    import dataclasses

    episodes = run_episodes("snp", "init", 1, seed=0, config=CFG, backend="light", arch="cpu")
    obs, actions = episodes[0].observations.copy(), episodes[0].actions.copy()
    obs[1, 1, 0, 0] = 0.5  # pixel 0 of step 1 half outside: masked, and SnP's label moved there
    actions[1, 0] = 0
    bad = write_dataset(tmp_path / "bad.npz", [dataclasses.replace(episodes[0], observations=obs, actions=actions)],
                        CFG)
    for algo, extra in (("bc", ["--holdout", "0"]), ("rl+bc", RL)):
        out = tmp_path / algo
        with pytest.raises(SystemExit):
            _train(out, algo, 8, "--dataset", str(bad), "--norm", "group", *extra)
        err = capsys.readouterr().err
        assert "1 of" in err and "row 1)" in err and "--no-outside-mask" in err and not out.exists()
    # the paper's unmasked heads accept it
    assert _train(tmp_path / "unmasked", "bc", 2, "--dataset", str(bad), "--holdout", "0",
                  "--no-outside-mask") == 0
