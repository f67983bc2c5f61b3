"""PPO (policies/ppo.py): GAE and the losses against hand-computed numbers, the first minibatch's ratio, seeded
determinism, RL+BC, validation, and a short training run that beats the untrained policy.

The networks here are small stand-ins with the interface of ``policies.networks`` (``PolicyNet(obs_shape,
pixels, variant, lambda_sigma)`` -> (logits_p, logits_s) with a Gaussian prior added, ``ValueNet(obs_shape,
variant)`` -> (B,)), so that these tests do not depend on the real ones."""

import math
import sys
import types
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

from agpnet_taichi import SimConfig
from agpnet_taichi.env import EnvConfig, GradingVectorEnv
from agpnet_taichi.sim.observation import ObservationConfig
from agpnet_taichi.policies.ppo import (NetPolicy, PPOConfig, gae, log_prob_entropy, ppo_losses,
                                        sample_actions, train_ppo)
from agpnet_taichi.experiments.rollout import run_episodes
from agpnet_taichi.env.scenarios import ScenarioConfig

TINY_SCENARIO = ScenarioConfig(rows=1, dump_rows=0, edge_graded_fraction=0.9)
"""What a 64 x 96-cell site (3.2 m x 4.8 m) holds: one row of piles, no dumper, the Edge platform at 90 %."""
TINY = EnvConfig(sim=SimConfig.small_dozer(shape=(64, 96)), scenario=TINY_SCENARIO,
                 observation=ObservationConfig(view=(64, 64)), max_actions=3)
"""The determinism setting: (2, 8, 8) observations, P = 64, three actions an episode."""
LEARN = EnvConfig(sim=SimConfig.small_dozer(shape=(64, 96)), scenario=TINY_SCENARIO,
                  observation=ObservationConfig(view=(96, 96), downsample_log2=4), max_actions=3)
"""The learning setting: a 96 x 96-cell view down-sampled by 16, (2, 6, 6) observations, P = 36. The view is
wider than the site (4.8 m against 3.2 m), so that about a third of its pixels lie outside and a careless
action fails (-10, terminated)."""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _ortho(layer, gain):
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class StandInPolicy(nn.Module):
    """A small fully convolutional policy with a Gaussian prior on the logits, centred on the view."""

    def __init__(self, obs_shape, pixels, variant=None, lambda_sigma=0.5):
        super().__init__()
        channels, rows, cols = obs_shape
        assert rows * cols == pixels
        self.body = nn.Sequential(_ortho(nn.Conv2d(channels, 8, 3, padding=1), math.sqrt(2)), nn.Tanh())
        self.head_p, self.head_s = _ortho(nn.Conv2d(8, 1, 1), 0.01), _ortho(nn.Conv2d(8, 1, 1), 0.01)
        r, c = torch.meshgrid(torch.arange(rows) - (rows - 1) / 2, torch.arange(cols) - (cols - 1) / 2,
                              indexing="ij")
        self.register_buffer("prior", (-(r**2 + c**2) / (2 * (lambda_sigma * rows) ** 2)).flatten())
        self.where = nn.Parameter(torch.zeros(2, pixels))
        """Learned logits per pixel, so that the net can prefer a place as well as a pattern."""

    def forward(self, obs):
        h = self.body(obs)
        return (self.head_p(h).flatten(1) + self.where[0] + self.prior,
                self.head_s(h).flatten(1) + self.where[1] + self.prior)


class StandInValue(nn.Module):
    def __init__(self, obs_shape, variant=None):
        super().__init__()
        n = int(np.prod(obs_shape))
        self.net = nn.Sequential(_ortho(nn.Linear(n, 64), math.sqrt(2)), nn.Tanh(), _ortho(nn.Linear(64, 1), 1.0))

    def forward(self, obs):
        return self.net(obs.flatten(1)).squeeze(-1)


def _nets(env_config, seed=0):
    torch.manual_seed(seed)
    obs = env_config.observation
    return StandInPolicy(obs.shape, obs.pixels), StandInValue(obs.shape)


# ---- GAE ----------------------------------------------------------------------------------------------------
def test_gae_against_hand_computed_values_with_both_kinds_of_ends():
    # gamma = lam = 0.5, so gamma * lam = 0.25; every number below is exact in binary.
    # env 0: terminated at t = 1 (no bootstrap there, its next_value 9 is ignored), runs on to the end at t = 3
    #        (bootstrap from the last observation's value, 2).
    # env 1: truncated at t = 1 (bootstrap from the final observation's value, 6), terminated at t = 3 (its
    #        next_value 7 is ignored).
    rewards = torch.tensor([[1.0, 0.0], [2.0, 1.0], [3.0, -1.0], [4.0, 2.0]])
    values = torch.tensor([[0.5, 1.0], [1.0, 2.0], [2.0, 0.0], [1.0, 4.0]])
    next_values = torch.tensor([[1.0, 2.0], [9.0, 6.0], [1.0, 4.0], [2.0, 7.0]])
    terminated = torch.tensor([[False, False], [True, False], [False, False], [False, True]])
    truncated = torch.tensor([[False, False], [False, True], [False, False], [False, False]])
    advantages, returns = gae(rewards, values, next_values, terminated, truncated, gamma=0.5, lam=0.5)
    # env 0, TD errors delta = r + 0.5 (1 - term) V' - V:
    #   t0: 1 + 0.5 * 1 - 0.5 = 1.0; t1: 2 + 0 - 1 = 1.0; t2: 3 + 0.5 * 1 - 2 = 1.5; t3: 4 + 0.5 * 2 - 1 = 4.0
    # advantages, backwards, carrying 0.25 A(t+1) only inside an episode:
    #   t3: 4.0; t2: 1.5 + 0.25 * 4.0 = 2.5; t1: 1.0 (the episode ends here); t0: 1.0 + 0.25 * 1.0 = 1.25
    # env 1, TD errors:
    #   t0: 0 + 0.5 * 2 - 1 = 0.0; t1: 1 + 0.5 * 6 - 2 = 2.0; t2: -1 + 0.5 * 4 - 0 = 1.0; t3: 2 + 0 - 4 = -2.0
    # advantages:
    #   t3: -2.0; t2: 1.0 + 0.25 * -2.0 = 0.5; t1: 2.0 (truncated: nothing from t2); t0: 0.0 + 0.25 * 2.0 = 0.5
    expected = torch.tensor([[1.25, 0.5], [1.0, 2.0], [2.5, 0.5], [4.0, -2.0]])
    assert torch.equal(advantages, expected)
    assert torch.equal(returns, expected + values)   # [[1.75, 1.5], [2.0, 4.0], [4.5, 0.5], [5.0, 2.0]]


def test_gae_ignores_next_values_at_termination_only():
    rewards, values = torch.ones(3, 2), torch.zeros(3, 2)
    terminated = torch.tensor([[True, False], [False, False], [False, False]])
    truncated = torch.tensor([[False, True], [False, False], [False, False]])
    base = gae(rewards, values, torch.zeros(3, 2), terminated, truncated, 0.9, 0.95)[0]
    bumped = torch.zeros(3, 2)
    bumped[0] = 100.0
    moved = gae(rewards, values, bumped, terminated, truncated, 0.9, 0.95)[0]
    assert moved[0, 0] == base[0, 0]                       # terminated: no bootstrap
    assert moved[0, 1] == pytest.approx(base[0, 1] + 90.0)  # truncated: bootstrap gamma * 100
    assert torch.equal(moved[1:], base[1:])


@pytest.mark.parametrize("kwargs, match", [
    ({"gamma": 1.5}, "gamma"), ({"lam": -0.1}, "lam"), ({"values": torch.zeros(3, 3)}, "one shape"),
])
def test_gae_rejects_bad_input(kwargs, match):
    args = dict(rewards=torch.zeros(3, 2), values=torch.zeros(3, 2), next_values=torch.zeros(3, 2),
                terminated=torch.zeros(3, 2, dtype=torch.bool), truncated=torch.zeros(3, 2, dtype=torch.bool),
                gamma=0.99, lam=0.95)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        gae(**args)


# ---- losses -------------------------------------------------------------------------------------------------
def test_ppo_losses_closed_form():
    ratio = torch.tensor([1.5, 0.5, 1.1])
    new_logp = torch.log(ratio).requires_grad_()
    old_logp = torch.zeros(3)
    advantages = torch.tensor([1.0, 1.0, -1.0])
    new_values, old_values = torch.tensor([1.0, 3.0, 2.0]), torch.tensor([0.0, 0.0, 2.0])
    returns = torch.full((3,), 2.0)
    entropy = torch.tensor([1.0, 2.0, 3.0])
    out = ppo_losses(new_logp, old_logp, advantages, new_values, old_values, returns, entropy, clip_coef=0.2,
                     vf_clip=0.5, ent_coef=0.1, vf_coef=0.5, norm_adv=False)
    # -A r = [-1.5, -0.5, 1.1]; -A clip(r, 0.8, 1.2) = [-1.2, -0.8, 1.1]; the larger: [-1.2, -0.5, 1.1], mean -0.2
    assert out["policy_loss"].item() == pytest.approx(-0.2)
    assert out["clipfrac"].item() == pytest.approx(2 / 3)              # |r - 1| > 0.2 for 1.5 and 0.5
    kl = ((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5)) + (0.1 - math.log(1.1))) / 3
    assert out["approx_kl"].item() == pytest.approx(kl, rel=1e-6)
    old_kl = -(math.log(1.5) + math.log(0.5) + math.log(1.1)) / 3
    assert out["old_approx_kl"].item() == pytest.approx(old_kl, rel=1e-6)
    # values: (V - R)^2 = [1, 1, 0]; clipped V_old + clip(V - V_old, +-0.5) = [0.5, 0.5, 2] -> [2.25, 2.25, 0]
    assert out["value_loss"].item() == pytest.approx(0.5 * 4.5 / 3)
    assert out["entropy"].item() == pytest.approx(2.0)
    assert out["loss"].item() == pytest.approx(-0.2 - 0.1 * 2.0 + 0.5 * 0.75)
    # Clipped samples give no gradient; the others -A r / N.
    out["loss"].backward()
    assert torch.allclose(new_logp.grad, torch.tensor([0.0, -0.5 / 3, 1.1 / 3]))
    unclipped = ppo_losses(new_logp, old_logp, advantages, new_values, old_values, returns, entropy, 0.2, None,
                           0.1, 0.5, norm_adv=False)
    assert unclipped["value_loss"].item() == pytest.approx(0.5 * 2 / 3)


def test_ppo_losses_normalize_advantages_per_minibatch():
    ratio = torch.tensor([1.0, 1.0, 1.1])
    zeros = torch.zeros(3)
    out = ppo_losses(torch.log(ratio), zeros, torch.tensor([1.0, 2.0, 3.0]), zeros, zeros, zeros, zeros, 0.2, None,
                     0.0, 0.0, norm_adv=True)
    # [1, 2, 3] normalizes to [-1, 0, 1] (std with Bessel's correction: 1); -A r = [1, 0, -1.1]
    assert out["policy_loss"].item() == pytest.approx(-0.1 / 3, rel=1e-6)
    with pytest.raises(ValueError, match="norm_adv"):
        ppo_losses(*(torch.zeros(1),) * 7, 0.2, None, 0.0, 0.0, norm_adv=True)


@pytest.mark.parametrize("kwargs, match", [
    ({"clip_coef": 0.0}, "clip_coef"), ({"vf_clip": -1.0}, "vf_clip"), ({"ent_coef": -0.1}, "ent_coef"),
    ({"vf_coef": math.nan}, "vf_coef"), ({"returns": torch.zeros(4)}, "one shape"),
])
def test_ppo_losses_reject_bad_input(kwargs, match):
    args = dict(new_logp=torch.zeros(3), old_logp=torch.zeros(3), advantages=torch.zeros(3),
                new_values=torch.zeros(3), old_values=torch.zeros(3), returns=torch.zeros(3), entropy=torch.zeros(3),
                clip_coef=0.2, vf_clip=0.2, ent_coef=0.01, vf_coef=0.5)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ppo_losses(**args)


def test_first_minibatch_ratio_is_exactly_one():
    """old_logp as the rollout computes it (one batch of B envs per step, prior included), new_logp on a
    shuffled minibatch of another size: the same numbers, so the clipped and unclipped losses agree."""
    policy_net, value_net = _nets(TINY)
    envs = GradingVectorEnv(4, "random", TINY, backend="light")
    obs, _ = envs.reset(seed=0)
    generator = torch.Generator().manual_seed(0)
    steps = []
    for _ in range(3):
        o = torch.as_tensor(obs)
        with torch.no_grad():
            logits_p, logits_s = policy_net(o)
            actions = sample_actions(logits_p, logits_s, generator)
            steps.append((o, actions, log_prob_entropy(logits_p, logits_s, actions)[0], value_net(o)))
        obs = envs.step(actions.numpy())[0]
    b_obs, b_actions, b_logp, b_values = (torch.cat(x) for x in zip(*steps))
    mb = torch.randperm(12, generator=generator)[:6]
    new_logp, entropy = log_prob_entropy(*policy_net(b_obs[mb]), b_actions[mb])
    new_values = value_net(b_obs[mb])
    assert torch.equal(new_logp, b_logp[mb])
    assert torch.equal((new_logp - b_logp[mb]).exp(), torch.ones(6))
    # The value MLP's matmul may round differently at another batch size (MKL picks its kernel by shape): the
    # values agree to float rounding, not always bit for bit.
    assert torch.allclose(new_values, b_values[mb], rtol=1e-6, atol=1e-7)
    advantages, returns = torch.randn(6, generator=generator), torch.randn(6, generator=generator)
    clipped = ppo_losses(new_logp, b_logp[mb], advantages, new_values, b_values[mb], returns, entropy, 0.2, 0.2,
                         0.01, 0.5)
    unclipped = ppo_losses(new_logp, b_logp[mb], advantages, new_values, b_values[mb], returns, entropy, 1e9, None,
                           0.01, 0.5)
    assert clipped["policy_loss"].item() == unclipped["policy_loss"].item()
    assert clipped["value_loss"].item() == pytest.approx(unclipped["value_loss"].item(), rel=1e-6)
    assert clipped["approx_kl"].item() == 0.0 and clipped["clipfrac"].item() == 0.0


# ---- training -----------------------------------------------------------------------------------------------
def _tiny(**kw):
    base = dict(num_envs=2, num_steps=4, total_steps=16, num_minibatches=2, update_epochs=2, scenario="random",
                backend="light", seed=3)
    base.update(kw)
    return PPOConfig(**base)


def test_train_ppo_is_deterministic_given_the_seed():
    deterministic = torch.are_deterministic_algorithms_enabled()
    runs = []
    for _ in range(2):
        policy_net, value_net = _nets(TINY)
        logged = []
        history = train_ppo(_tiny(), TINY, policy_net, value_net, log=lambda step, m, to=logged: to.append((step, m)))
        runs.append((history, logged, [p.detach().clone() for p in [*policy_net.parameters(),
                                                                     *value_net.parameters()]]))
    (h1, log1, w1), (h2, _, w2) = runs
    assert len(h1) == _tiny().num_iterations == 2
    assert [s for s, _ in log1] == [m["step"] for m in h1] == [8, 16]
    assert [m for _, m in log1] == h1
    for a, b in zip(h1, h2):
        assert set(a) >= {"policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance",
                          "SPS", "episode_return", "episode_length", "episode_done", "episode_failed", "episodes",
                          "learning_rate", "epochs"}
        same = {k: a[k] for k in a if k not in ("SPS", "time")}
        assert same == {k: b[k] for k in b if k not in ("SPS", "time")}
    assert sum(m["episodes"] for m in h1) > 0 and all(math.isfinite(m["episode_return"]) for m in h1
                                                      if m["episodes"])
    assert all(0 <= m["episode_done"] <= 1 and 0 <= m["episode_failed"] <= 1 and m["episode_done"] + m["episode_failed"]
               <= 1 for m in h1 if m["episodes"])
    assert all(torch.equal(a, b) for a, b in zip(w1, w2))
    assert not all(torch.equal(a, b) for a, b in zip(w1, [p.detach() for p in _nets(TINY)[0].parameters()]))
    assert torch.are_deterministic_algorithms_enabled() == deterministic


def test_train_ppo_first_minibatch_has_ratio_one_and_schedules():
    # One minibatch of one epoch: the whole update is a first minibatch, so its ratio is exactly 1.
    history = train_ppo(_tiny(num_minibatches=1, update_epochs=1, lr=1e-3), TINY, *_nets(TINY))
    assert all(m["approx_kl"] == 0.0 and m["clipfrac"] == 0.0 and m["old_approx_kl"] == 0.0 for m in history)
    assert [m["learning_rate"] for m in history] == [1e-3, 5e-4]       # annealed linearly, CleanRL's way
    # A target_kl nothing satisfies stops every update after its first epoch.
    history = train_ppo(_tiny(update_epochs=3, target_kl=1e-12, anneal_lr=False), TINY, *_nets(TINY))
    assert [m["epochs"] for m in history] == [1, 1] and {m["learning_rate"] for m in history} == {2.5e-4}


def test_train_ppo_adds_the_bc_loss(monkeypatch):
    """bc_coef > 0: l_b L_BC on the expert data joins the PPO loss (a cross-entropy stand-in for policies.bc)."""
    calls = []

    def bc_loss(logits_p, logits_s, actions):
        calls.append((logits_p.shape, logits_s.shape, actions.shape))
        return nn.functional.cross_entropy(logits_p, actions[:, 0]) + nn.functional.cross_entropy(logits_s,
                                                                                                  actions[:, 1])

    monkeypatch.setitem(sys.modules, "agpnet_taichi.policies.bc", types.SimpleNamespace(bc_loss=bc_loss))
    observations = GradingVectorEnv(8, "random", TINY, backend="light").reset(seed=100)[0]
    actions = np.tile([[5, 42]], (len(observations), 1))

    def expert_logp(policy_net):
        with torch.no_grad():
            logits = policy_net(torch.as_tensor(observations))
            return log_prob_entropy(*logits, torch.as_tensor(actions))[0].mean().item()

    config = _tiny(bc_coef=10.0, lr=2e-2, total_steps=32, update_epochs=4)
    policy_net, value_net = _nets(TINY)
    before = expert_logp(policy_net)
    history = train_ppo(config, TINY, policy_net, value_net, expert_data=(observations, actions))
    with_bc = expert_logp(policy_net)
    assert len(calls) == 4 * 4 * 2 and calls[0] == ((4, 64), (4, 64), (4, 2))
    assert history[-1]["bc_loss"] < history[0]["bc_loss"]
    policy_net, value_net = _nets(TINY)
    train_ppo(replace(config, bc_coef=0.0), TINY, policy_net, value_net, expert_data=(observations, actions))
    without_bc = expert_logp(policy_net)
    assert len(calls) == 32
    assert "bc_loss" not in train_ppo(replace(config, bc_coef=0.0, total_steps=8), TINY, *_nets(TINY))[0]
    print(before, with_bc, without_bc)
    assert with_bc > before + 1 and with_bc > without_bc + 1


@pytest.mark.parametrize("kwargs, match", [
    ({"num_envs": 0}, "num_envs"), ({"num_steps": 2.5}, "num_steps"), ({"lr": 0.0}, "lr"),
    ({"gamma": 1.01}, "gamma"), ({"gae_lambda": -0.5}, "gae_lambda"), ({"num_minibatches": 3}, "num_minibatches"),
    ({"num_minibatches": 8}, "num_minibatches"), ({"update_epochs": 0}, "update_epochs"),
    ({"clip_coef": -0.2}, "clip_coef"), ({"ent_coef": -1.0}, "ent_coef"), ({"vf_coef": math.inf}, "vf_coef"),
    ({"max_grad_norm": 0}, "max_grad_norm"), ({"target_kl": 0.0}, "target_kl"), ({"seed": -1}, "seed"),
    ({"bc_coef": -0.5}, "bc_coef"), ({"scenario": "flat"}, "scenario"), ({"backend": "gpu"}, "backend"),
    ({"storage": "disk"}, "storage"), ({"arch": "tpu"}, "arch"), ({"total_steps": 4}, "total_steps"),
    ({"norm_adv": 1}, "norm_adv"),
])
def test_ppo_config_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _tiny(**kwargs)


class _WrongHeads(nn.Module):
    def __init__(self):
        super().__init__()
        self.w = nn.Linear(1, 1)

    def forward(self, obs):
        return torch.zeros(len(obs), 3), torch.zeros(len(obs), 3)


def test_train_ppo_rejects_bad_input_before_building_anything(monkeypatch):
    from agpnet_taichi.policies import ppo

    def no_env(*args, **kwargs):
        raise AssertionError("the env was built before the input was checked")

    monkeypatch.setattr(ppo, "GradingVectorEnv", no_env)
    policy_net, value_net = _nets(TINY)
    obs_shape = TINY.observation.shape
    with pytest.raises(ValueError, match="config"):
        train_ppo({"num_envs": 2}, TINY, policy_net, value_net)
    with pytest.raises(ValueError, match="env_config"):
        train_ppo(_tiny(), "tiny", policy_net, value_net)
    with pytest.raises(ValueError, match="policy_net"):
        train_ppo(_tiny(), TINY, _WrongHeads(), value_net)
    with pytest.raises(ValueError, match="value_net"):
        train_ppo(_tiny(), TINY, policy_net, lambda obs: obs)
    batch_normed = StandInPolicy(obs_shape, TINY.observation.pixels)
    batch_normed.body.insert(1, nn.BatchNorm2d(8))
    with pytest.raises(ValueError, match="policy_net must not hold batch norms"):
        train_ppo(_tiny(), TINY, batch_normed, value_net)
    with pytest.raises(ValueError, match="expert_data must be given"):
        train_ppo(_tiny(bc_coef=1.0), TINY, policy_net, value_net)
    with pytest.raises(ValueError, match="expert_data"):
        train_ppo(_tiny(bc_coef=1.0), TINY, policy_net, value_net,
                  expert_data=(np.zeros((3, *obs_shape), np.float32), np.zeros((2, 2), np.int64)))
    with pytest.raises(ValueError, match=r"\[0, 64\)"):
        train_ppo(_tiny(bc_coef=1.0), TINY, policy_net, value_net,
                  expert_data=(np.zeros((3, *obs_shape), np.float32), np.full((3, 2), 64)))
    with pytest.raises(ValueError, match="log"):
        train_ppo(_tiny(), TINY, policy_net, value_net, log="tensorboard")


def test_ppo_beats_the_untrained_policy_on_a_tiny_scenario():
    """1024 steps of Init on the learning setting (about 15 s on two cores). The untrained policy's greedy
    actions soon leave the site (-10 and the episode ends); the trained one's stay in. Both are evaluated greedily
    on the same 16 seeds."""
    def mean_return(policy_net):
        episodes = run_episodes(NetPolicy(policy_net), "init", 16, seed=10_000, config=LEARN, backend="light")
        return float(np.mean([e.total_reward for e in episodes])), float(np.mean([e.failed for e in episodes]))

    policy_net, value_net = _nets(LEARN, seed=0)
    before, failed_before = mean_return(policy_net)
    config = PPOConfig(num_envs=8, num_steps=8, total_steps=1024, lr=2e-2, gamma=0.9, num_minibatches=2,
                       update_epochs=4, scenario="init", backend="light", seed=0)
    history = train_ppo(config, LEARN, policy_net, value_net)
    after, failed_after = mean_return(policy_net)
    assert after > before, (before, after, failed_before, failed_after)
    assert failed_after <= failed_before
    assert history[-1]["entropy"] < history[0]["entropy"]
