"""DAgger's pieces: relabelling a learner's episodes with the expert's actions (``agpnet collect --label``),
training on several datasets together, and starting a run from another run's policy (``--init``, ``--norm``)."""

import numpy as np
import pytest
import torch

from agpnet_taichi.cli import main
from agpnet_taichi.experiments.collect import relabel
from agpnet_taichi.env.dataset import concat_datasets, load_dataset, write_dataset
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.policies import SnPPolicy
from agpnet_taichi.policies.checkpoint import load_checkpoint
from agpnet_taichi.experiments.rollout import run_episodes

MAX_ACTIONS = 4
CFG = EnvConfig(max_actions=MAX_ACTIONS)
LIGHT = ["--backend", "light", "--arch", "cpu", "--max-actions", str(MAX_ACTIONS)]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("dagger")
    snp = run_episodes("snp", "init", 2, seed=0, config=CFG, backend="light", arch="cpu")
    rnd = run_episodes("random", "edge", 2, seed=7, config=CFG, backend="light", arch="cpu")
    dagger = relabel(rnd, SnPPolicy(CFG), "random>snp")  # a DAgger round: random's states, SnP's labels
    return {"snp": str(write_dataset(root / "snp.npz", snp, CFG)),
            "random": str(write_dataset(root / "random.npz", rnd, CFG)),
            "dagger": str(write_dataset(root / "dagger.npz", dagger, CFG)), "root": root, "random_eps": rnd}


def test_relabel_gives_the_expert_actions_on_the_actor_states(files):
    eps = files["random_eps"]
    expert = SnPPolicy(CFG)
    out = relabel(eps, expert, "random>snp")
    for before, after in zip(eps, out):
        np.testing.assert_array_equal(after.observations, before.observations)
        np.testing.assert_array_equal(after.actions, expert.act(before.observations))
        np.testing.assert_array_equal(after.rewards, before.rewards)
        assert after.policy == "random>snp" and after.seed == before.seed
    assert any(not np.array_equal(a.actions, b.actions) for a, b in zip(eps, out))  # random is not SnP


def test_collect_label_writes_the_relabelled_episodes(tmp_path, files):
    out = tmp_path / "dag.npz"
    assert main(["collect", "--policy", "random", "--label", "snp", "--scenario", "edge", "--episodes", "2",
                 "--seed", "7", "--out", str(out), *LIGHT]) == 0
    data = load_dataset(out, CFG)
    want = relabel(files["random_eps"], SnPPolicy(CFG), "x")
    np.testing.assert_array_equal(data.actions, np.concatenate([e.actions for e in want]))
    np.testing.assert_array_equal(data.episode_seed, [7, 8])
    assert data.policy == "random>snp" and data.user_meta["collect"]["label"] == "snp"


def test_collect_label_unknown_is_refused_before_running(tmp_path):
    out = tmp_path / "dag.npz"
    with pytest.raises(SystemExit):
        main(["collect", "--policy", "random", "--label", "nobody", "--episodes", "1", "--out", str(out), *LIGHT])
    assert not out.exists()


def test_concat_datasets_renumbers_and_merges(files):
    a, b = load_dataset(files["snp"]), load_dataset(files["random"])
    both = concat_datasets([a, b])
    assert len(both) == len(a) + len(b) and both.episodes() == 4
    np.testing.assert_array_equal(both.observations, np.concatenate([a.observations, b.observations]))
    np.testing.assert_array_equal(both.episode, np.repeat(np.arange(4), both.episode_length))
    assert both.scenarios == ["init", "edge"]
    np.testing.assert_array_equal(both.episode_scenario, [0, 0, 1, 1])
    assert both.policy == "snp+random"
    for k in range(4):  # episode_rows still finds each episode's steps
        src, j = (a, k) if k < 2 else (b, k - 2)
        np.testing.assert_array_equal(both.actions[both.episode_rows(k)], src.actions[src.episode_rows(j)])


def test_concat_datasets_refuses_another_config(tmp_path, files):
    other = EnvConfig(max_actions=MAX_ACTIONS + 1)
    eps = run_episodes("snp", "init", 1, seed=0, config=other, backend="light", arch="cpu")
    path = write_dataset(tmp_path / "other.npz", eps, other)
    with pytest.raises(ValueError, match="max_actions"):
        concat_datasets([load_dataset(files["snp"]), load_dataset(path)])


def _train(out, algo, steps, *extra):
    return main(["train", "--algo", algo, "--total-steps", str(steps), "--out", str(out), *extra])


def test_train_bc_on_two_datasets_then_rl_bc_from_its_policy(tmp_path, files):
    bc = tmp_path / "bc"
    # the random policy's own labels choose pixels outside the site, which the outside mask forbids
    assert _train(bc, "bc", 3, "--dataset", files["snp"], files["dagger"], "--norm", "group", "--seed", "1",
                  "--batch-size", "8", "--holdout", "0.25", *LIGHT) == 0
    net, meta = load_checkpoint(bc / "checkpoint.pt", CFG)
    assert net.norm == "group" and meta["user"]["train"]["dataset"] == [files["snp"], files["dagger"]]
    rl = tmp_path / "rlbc"
    assert _train(rl, "rl+bc", 8, "--dataset", files["snp"], "--init", str(bc / "checkpoint.pt"), "--num-envs", "2",
                  "--num-steps", "4", "--num-minibatches", "2", "--update-epochs", "1", "--stop-after", "1",
                  *LIGHT) == 0
    # stopped after one update: the policy moved away from the init, starting from it
    start = torch.load(rl / "training_state.pt", weights_only=False)["policy"]
    assert any(not torch.equal(start[k], v) for k, v in net.state_dict().items())
    fresh = tmp_path / "fresh"
    assert _train(fresh, "rl+bc", 8, "--dataset", files["snp"], "--num-envs", "2", "--num-steps", "4",
                  "--num-minibatches", "2", "--update-epochs", "1", "--stop-after", "1", *LIGHT) == 0
    fresh_state = torch.load(fresh / "training_state.pt", weights_only=False)["policy"]
    # one small update from the init stays much nearer the init than a fresh net is
    key = "encoder.embed.0.weight"
    assert (start[key] - net.state_dict()[key]).abs().max() < (fresh_state[key] - net.state_dict()[key]).abs().max()


@pytest.mark.parametrize("extra, message", [
    (["--norm", "batch"], "norm 'batch' cannot train with rl"),
    (["--init", "missing.pt"], "missing.pt"),
])
def test_rl_refuses_bad_norm_and_init(tmp_path, extra, message, capsys):
    out = tmp_path / "run"
    with pytest.raises(SystemExit):
        _train(out, "rl", 8, "--num-envs", "2", "--num-steps", "4", *extra, *LIGHT)
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_init_with_another_norm_is_refused(tmp_path, files, capsys):
    bc = tmp_path / "bc"
    assert _train(bc, "bc", 2, "--dataset", files["snp"], "--batch-size", "8", "--holdout", "0", *LIGHT) == 0
    out = tmp_path / "rl"
    with pytest.raises(SystemExit):
        _train(out, "rl", 8, "--num-envs", "2", "--num-steps", "4", "--init", str(bc / "checkpoint.pt"), *LIGHT)
    assert "'norm': 'batch'" in (err := capsys.readouterr().err) and "norm and outside_mask must match" in err
    assert not out.exists()
    # a policy without the outside mask does not start a masked run either
    free = tmp_path / "free"
    assert _train(free, "bc", 2, "--dataset", files["snp"], "--batch-size", "8", "--holdout", "0", "--norm", "group",
                  "--no-outside-mask", *LIGHT) == 0
    with pytest.raises(SystemExit):
        _train(out, "rl", 8, "--num-envs", "2", "--num-steps", "4", "--init", str(free / "checkpoint.pt"), *LIGHT)
    assert "'outside_mask': False" in capsys.readouterr().err and not out.exists()
