"""Behaviour cloning of SnP, checkpoints, and a checkpoint as a policy in the rollout and the CLI.

One small SnP dataset (light backend, short episodes) is collected once per module; BC trains a YOLO-lite
policy on it with whole episodes held out."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from agpnet_taichi.cli import main
from agpnet_taichi.env.dataset import load_dataset, write_dataset
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.policies import make_policy
from agpnet_taichi.policies.bc import BCConfig, action_agreement, bc_loss, split_episodes, train_bc
from agpnet_taichi.policies.checkpoint import NetworkPolicy, load_checkpoint, save_checkpoint
from agpnet_taichi.policies.networks import PolicyNet, ValueNet
from agpnet_taichi.experiments.rollout import run_episodes

CFG = EnvConfig(max_actions=8)
"""Short episodes: SnP's first actions, before the light backend's leftovers make it repeat itself."""
LIGHT = dict(backend="light", arch="cpu")
EPISODES = 8
"""Per scenario: 24 episodes, 192 steps."""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    episodes = []
    for i, scenario in enumerate(("init", "continuous", "edge")):
        episodes += run_episodes("snp", scenario, EPISODES, seed=1000 * i, config=CFG, **LIGHT)
    path = write_dataset(tmp_path_factory.mktemp("bc") / "snp.npz", episodes, CFG)
    return load_dataset(path, CFG)


@pytest.fixture(scope="module")
def trained(dataset):
    return train_bc(dataset, BCConfig(epochs=20, holdout=0.25, seed=0))


def test_bc_agrees_with_snp_on_held_out_episodes(dataset, trained):
    net, history = trained
    hold, train = history["holdout_episodes"], history["train_episodes"]
    assert len(hold) == 6 and len(train) == 18 and not set(hold) & set(train)
    assert sorted(hold + train) == list(range(dataset.episodes()))
    assert history["holdout_steps"] == sum(int(dataset.episode_length[k]) for k in hold)
    first, last = history["epochs"][0], history["epochs"][-1]
    assert len(history["epochs"]) == 20 and last["train_loss"] < 0.7 * first["train_loss"]
    chance = history["chance"]
    assert chance == 1 / 576
    # measured (seed 0, 42 held-out steps): p exact 0.214, p within one pixel 0.524, s exact 0.071, s within
    # one 0.238 (seeds 0-4: p within one 0.42-0.74, p exact 0.21-0.32, s within one 0.16-0.36). Chance is
    # 1/576 exact and at most 9/576 = 0.016 within one pixel.
    assert last["p_within1"] > 20 * 9 * chance  # 0.31: 1.7x margin on the measured 0.524
    assert last["p_exact"] > 60 * chance  # 0.10: 2x margin
    assert last["s_within1"] > 4 * 9 * chance  # 0.0625: 3.8x margin; s, planned after the push, is harder
    # more than the expert's favourite pixel: the most common training p scores 0.286 within one pixel here (SnP
    # finishes Edge on the light backend in 3-6 actions, whose pushes are much alike)
    train_rows = np.flatnonzero(np.isin(dataset.episode, train))
    hold_rows = np.flatnonzero(np.isin(dataset.episode, hold))
    favourite = np.bincount(dataset.actions[train_rows, 0]).argmax()
    baseline = action_agreement(np.full((len(hold_rows), 2), favourite), dataset.actions[hold_rows], (24, 24))
    assert last["p_within1"] > 1.5 * baseline["p_within1"]  # measured 1.8x (seeds 0-4: 1.3-3.3x)
    # the agreement is the argmax policy's: the same numbers from NetworkPolicy on the held-out rows
    chosen = NetworkPolicy(net, "bc", inside_only=False).act(dataset.observations[hold_rows])
    assert action_agreement(chosen, dataset.actions[hold_rows], (24, 24)) == {k: last[k] for k in
                                                                         ("p_exact", "p_within1", "s_exact",
                                                                          "s_within1")}


def test_bc_is_seeded(dataset, trained):
    _, history = trained
    again = train_bc(dataset, BCConfig(epochs=2, holdout=0.25, seed=0))[1]
    assert again["holdout_episodes"] == history["holdout_episodes"]
    assert again["epochs"] == history["epochs"][:2]  # same weights, same shuffles: the same numbers
    other = train_bc(dataset, BCConfig(epochs=1, holdout=0.25, seed=1))[1]
    assert other["holdout_episodes"] != history["holdout_episodes"]


def test_bc_loss_split_and_config():
    logits = torch.zeros(3, 4)
    actions = torch.tensor([[0, 1], [2, 3], [1, 1]])
    assert math.isclose(float(bc_loss(logits, logits, actions)), 2 * math.log(4), rel_tol=1e-6)
    peaked = torch.full((3, 4), -50.0)
    peaked[torch.arange(3), actions[:, 0]] = 0
    assert float(bc_loss(peaked, logits, actions)) == pytest.approx(math.log(4), abs=1e-6)
    with pytest.raises(ValueError, match=r"actions must be an integer tensor of shape \(3, 2\)"):
        bc_loss(logits, logits, actions.float())
    train, hold = split_episodes(10, 0.25, np.random.default_rng(0))
    assert len(hold) == 2 and len(train) == 8 and sorted([*train, *hold]) == list(range(10))
    assert len(split_episodes(10, 0.0, np.random.default_rng(0))[1]) == 0
    assert len(split_episodes(2, 0.9, np.random.default_rng(0))[0]) == 1  # at least one to train on
    assert action_agreement(np.array([[0, 25]]), np.array([[25, 0]]), (24, 24)) == {
        "p_exact": 0.0, "p_within1": 1.0, "s_exact": 0.0, "s_within1": 1.0}  # (0,0) and (1,1): diagonal neighbours
    for kwargs, match in ((dict(lr=0), r"lr must be a finite number > 0"), (dict(epochs=0), r"epochs.*\[1, "),
                          (dict(batch_size=0), r"batch_size.*\[1, "), (dict(weight_decay=-1), "weight_decay"),
                          (dict(seed=-1), r"seed.*\[0, 2\^63\)"), (dict(holdout=1.0), r"holdout.*\[0, 1\)"),
                          (dict(variant="vgg"), "variant"), (dict(lambda_sigma=5), r"lambda_sigma.*\[1, 4\]")):
        with pytest.raises(ValueError, match=match):
            BCConfig(**kwargs)


def test_train_bc_refuses_bad_input(dataset):
    with pytest.raises(ValueError, match="dataset must be a Dataset"):
        train_bc(object())
    with pytest.raises(ValueError, match="config must be a BCConfig"):
        train_bc(dataset, {"lr": 1e-3})
    other = PolicyNet((2, 16, 16), 256)
    with pytest.raises(ValueError, match=r"net must be a PolicyNet for observations of shape \(2, 24, 24\)"):
        train_bc(dataset, BCConfig(epochs=1), net=other)


def test_checkpoint_round_trip(tmp_path, trained):
    net, history = trained
    path = save_checkpoint(tmp_path / "bc.pt", net, {"history": history, "note": "test"}, config=CFG)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # the temporary file is gone
    loaded, meta = load_checkpoint(path, CFG)
    assert isinstance(loaded, PolicyNet) and not loaded.training
    assert meta["format"] == "agpnet-checkpoint" and meta["format_version"] == 1 and meta["network"] == "PolicyNet"
    assert meta["kwargs"] == net.constructor_args() and meta["user"]["note"] == "test"
    assert meta["user"]["history"]["holdout_episodes"] == history["holdout_episodes"]
    x = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (5, 2, 24, 24)).astype(np.float32))
    with torch.no_grad():
        for a, b in zip(net(x), loaded(x), strict=True):
            assert torch.equal(a, b)
    value = ValueNet.for_config(CFG, "resnet")
    value.eval()
    loaded_value, _ = load_checkpoint(save_checkpoint(tmp_path / "v.pt", value, config=CFG))
    with torch.no_grad():
        assert torch.equal(value(x), loaded_value(x))
    # NetworkPolicy: deterministic argmax, or seeded draws
    policy = NetworkPolicy(loaded, "bc")
    assert policy.name == "bc" and policy.act(x.numpy()).dtype == np.int64
    assert np.array_equal(policy.act(x.numpy()), policy.act(x))
    draws = [NetworkPolicy(loaded, "bc", sample=True, seed=4).act(x) for _ in range(2)]
    assert draws[0].shape == (5, 2) and np.array_equal(*draws)


def test_network_policy_keeps_p_and_s_inside_the_site(trained):
    net, _ = trained
    obs = np.zeros((3, 2, 24, 24), np.float32)
    obs[:, 0] = np.random.default_rng(1).uniform(-0.2, 0.2, (3, 24, 24))
    obs[0, 1, 12:] = 1.0  # the rows around the dozer (pixel row 18), where the prior peaks, lie outside
    obs[1, 1, 12:] = 0.25  # partly outside
    obs[2, 1] = 1.0  # nothing inside: the heads choose unmasked
    inside = obs[:, 1].reshape(3, -1) == 0
    wholly_out = obs[:, 1].reshape(3, -1) == 1
    # the net's own mask (outside_mask, what training sees) takes out the pixels at least half outside ...
    unmasked = PolicyNet(**{**net.constructor_args(), "outside_mask": False})
    unmasked.load_state_dict(net.state_dict())
    unmasked.eval()
    assert wholly_out[0, NetworkPolicy(unmasked, "bc", inside_only=False).act(obs)[0]].any()  # it would step out
    free = NetworkPolicy(net, "bc", inside_only=False).act(obs)
    assert not wholly_out[0, free[0]].any()
    # ... but not those partly outside, which the stricter act-time mask (inside_only) takes out too
    assert not inside[1, free[1]].all()
    kept = NetworkPolicy(net, "bc").act(obs)
    for b in (0, 1):
        assert inside[b, kept[b]].all()
        # the masked choice is the best pixel inside
        with torch.no_grad():
            lp, ls = net(torch.from_numpy(obs[b:b + 1]))
        for head, logits in enumerate((lp[0], ls[0])):
            assert kept[b, head] == int(torch.where(torch.from_numpy(inside[b]), logits, -torch.inf).argmax())
    assert np.array_equal(kept[2], free[2])
    draws = NetworkPolicy(net, "bc", sample=True, seed=3).act(np.repeat(obs[:1], 50, axis=0))
    assert inside[0, draws].all()


def test_corrupted_and_mismatched_checkpoints_are_refused(tmp_path, trained):
    net, _ = trained
    path = save_checkpoint(tmp_path / "bc.pt", net, config=CFG)
    blob = path.read_bytes()
    cases = {
        "truncated.pt": (blob[: len(blob) // 2], "not a readable checkpoint"),
        "garbage.pt": (b"not a checkpoint at all" * 10, "not a readable checkpoint"),
    }
    # a flipped byte inside the largest tensor's data: torch reads it, the digest does not match
    flipped = bytearray(blob)
    i = len(blob) // 2
    flipped[i] ^= 0xFF
    cases["flipped.pt"] = (bytes(flipped), "corrupted")
    for name, (data, match) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ValueError, match=f"{name}: .*{match}"):
            load_checkpoint(tmp_path / name)
    with pytest.raises(ValueError, match="no such checkpoint file"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match=r"bc.pt: the network was made for another config: max_actions: file 8, "
                                         r"expected 40"):
        load_checkpoint(path, EnvConfig())
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="other.pt: format must be 'agpnet-checkpoint'"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"net reads observations of shape \(2, 24, 24\), but config's are "
                                         r"\(2, 16, 16\)"):
        cfg16 = dataclasses.replace(CFG, observation=dataclasses.replace(CFG.observation, view=(128, 128)))
        save_checkpoint(tmp_path / "x.pt", net, config=cfg16)
    with pytest.raises(ValueError, match=r"meta\.a must be JSON-serializable"):
        save_checkpoint(tmp_path / "x.pt", net, {"a": object()}, config=CFG)
    assert not (tmp_path / "x.pt").exists()


def test_checkpoint_as_a_policy_in_rollout_and_cli(tmp_path, trained, capsys):
    net, _ = trained
    path = save_checkpoint(tmp_path / "bc_yolo.pt", net, config=CFG)
    policy = make_policy(str(path), CFG)
    assert isinstance(policy, NetworkPolicy) and policy.name == "bc_yolo"
    assert make_policy(path, CFG).name == "bc_yolo"  # a pathlib.Path too
    eps = run_episodes(str(path), "edge", 2, seed=3, config=CFG, **LIGHT)
    assert [e.policy for e in eps] == ["bc_yolo"] * 2 and all(1 <= e.length <= 8 for e in eps)
    again = run_episodes(policy, "edge", 2, seed=3, config=CFG, num_envs=1, **LIGHT)
    assert [e.actions.tolist() for e in again] == [e.actions.tolist() for e in eps]  # deterministic
    with pytest.raises(ValueError, match=r"policy must be one of \('snp', 'random', 'greedy', 'agpnet', 'rl_init', 'rl_mix'\) or the path of a "
                                         r"checkpoint file"):
        make_policy(str(tmp_path / "nothing.pt"), CFG)
    with pytest.raises(ValueError, match="made for another config"):
        make_policy(str(path), EnvConfig())
    value = save_checkpoint(tmp_path / "value.pt", ValueNet.for_config(CFG, "yolo"), config=CFG)
    with pytest.raises(ValueError, match="value.pt: holds a ValueNet, not a PolicyNet"):
        make_policy(str(value), CFG)
    assert main(["evaluate", "--policy", str(path), "snp", "--scenario", "edge", "--episodes", "1", "--backend",
                 "light", "--arch", "cpu", "--max-actions", "8"]) == 0
    out = capsys.readouterr().out
    assert f"| {path} | edge |" in out and "| snp | edge |" in out
    with pytest.raises(SystemExit):
        main(["evaluate", "--policy", str(tmp_path / "nothing.pt"), "--backend", "light"])
    assert "must be one of ('snp', 'random', 'greedy', 'agpnet', 'rl_init', 'rl_mix') or the path of a checkpoint file" in capsys.readouterr().err
