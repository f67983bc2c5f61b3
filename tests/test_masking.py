"""Invalid-action masking inside the distribution (as MaskablePPO), on the real ``PolicyNet``.

The outside mask is applied in ``PolicyNet.forward`` (``mask_outside``), and every learner reads the heads through
it, so the rollout's sampling, the PPO update's log-probs and entropy and the BC loss all see one masked
categorical, as sb3-contrib's MaskablePPO does. These tests check that against computations of their own
(numpy, float64): the log-probability of an action and the entropy are over the valid pixels only, with the
Gaussian prior as ``GaussianPrior`` defines it; the PPO ratio of the first minibatch is exactly 1 in
``train_ppo``; and the BC loss, or a whole bc or rl+bc training run, does not change when the logits of masked
pixels do. Each test also checks that without the mask its numbers differ, so that it can fail."""

import contextlib
import math

import numpy as np
import pytest
import torch
from torch import nn

from agpnet_taichi import SimConfig
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.env.scenarios import ScenarioConfig
from agpnet_taichi.policies import ppo
from agpnet_taichi.policies.bc import bc_loss
from agpnet_taichi.policies.networks import PolicyNet, ValueNet, entropy, log_prob
from agpnet_taichi.sim.observation import ObservationConfig

SMALL = EnvConfig(sim=SimConfig.small_dozer(shape=(64, 96)),
                  scenario=ScenarioConfig(rows=1, dump_rows=0, edge_graded_fraction=0.9),
                  observation=ObservationConfig(view=(96, 96), downsample_log2=4), max_actions=3)
"""(2, 6, 6) observations, P = 36; the view is wider than the site, so about a third of its pixels lie outside."""
P = SMALL.observation.pixels

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _net(outside_mask=True, seed=0, config=SMALL) -> PolicyNet:
    """A group-normed PolicyNet whose heads give logits of order 1 (the init's are ~0.01: the prior alone)."""
    torch.manual_seed(seed)
    net = PolicyNet.for_config(config, "yolo", norm="group", outside_mask=outside_mask)
    with torch.no_grad():
        for head in (net.head_p, net.head_s):
            head.bias.copy_(torch.randn(head.bias.shape))
            head.weight.mul_(100.0)
    return net


def _twin(net: PolicyNet) -> PolicyNet:
    """The same weights without the mask."""
    free = PolicyNet(**{**net.constructor_args(), "outside_mask": False})
    free.load_state_dict(net.state_dict())
    return free


@contextlib.contextmanager
def _raw_heads(net: PolicyNet):
    """Record the heads' raw outputs (before prior and mask) of every forward of ``net``: list of (p, s)."""
    calls, last = [], {}

    def hook(name):
        def record(module, args, out):
            last[name] = out.detach().double().numpy().copy()
            if len(last) == 2:
                calls.append((last.pop("p"), last.pop("s")))
        return record

    handles = [net.head_p.register_forward_hook(hook("p")), net.head_s.register_forward_hook(hook("s"))]
    try:
        yield calls
    finally:
        for h in handles:
            h.remove()


def _log_prior(net: PolicyNet) -> np.ndarray:
    """log N(pixel centre; dozer, sigma^2 I) over the view, normalized over all pixels, sigma = the view's
    half-diagonal / lambda_sigma (the paper's Gaussian layer, as GaussianPrior documents it)."""
    _, rows, cols = net.obs_shape
    sigma = 0.5 * math.hypot(rows, cols) / net.lambda_sigma
    r = np.arange(rows) + 0.5 - net.dozer[0]
    c = np.arange(cols) + 0.5 - net.dozer[1]
    log_p = (-(r[:, None] ** 2 + c[None, :] ** 2) / (2 * sigma**2)).ravel()
    return log_p - np.logaddexp.reduce(log_p)


def _valid(obs: np.ndarray) -> np.ndarray:
    """(B, P) bool: pixels with less than half their samples outside the site; a row with none keeps all."""
    valid = obs[:, 1].reshape(len(obs), -1) < 0.5
    valid[~valid.any(1)] = True
    return valid


def _reference(raw: np.ndarray, log_prior: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """log-softmax of raw + prior over the valid pixels of each row; -inf elsewhere."""
    logits = np.where(valid, raw + log_prior, -np.inf)
    return logits - np.logaddexp.reduce(logits, axis=1, keepdims=True)


def _entropy_reference(logp: np.ndarray) -> np.ndarray:
    p = np.exp(logp)
    return -np.sum(p * np.where(p > 0, logp, 0.0), axis=1)  # 0 log 0 = 0


def _obs(b: int, seed: int) -> np.ndarray:
    """Observations whose outside channel takes the values 0, 1/4, 1/2, 3/4 and 1 (1/2 is masked), one row
    wholly outside (it stays unmasked) and one wholly inside."""
    rng = np.random.default_rng(seed)
    obs = np.empty((b, *SMALL.observation.shape), np.float32)
    obs[:, 0] = rng.uniform(-1, 1, obs[:, 0].shape)
    obs[:, 1] = rng.choice([0.0, 0.25, 0.5, 0.75, 1.0], obs[:, 1].shape)
    obs[0, 1], obs[1, 1] = 1.0, 0.0
    return obs


# ---- (a) and (b): log-probability and entropy over the valid pixels --------------------------------------
def test_log_prob_of_every_action_is_the_log_softmax_over_the_valid_pixels_only():
    net = _net()
    obs = _obs(6, seed=1)
    valid = _valid(obs)
    assert valid[0].all() and valid[1].all() and not valid[2:].all(axis=1).any()
    # in each of the 6 states: every pixel as p with a valid s, then a valid p with every pixel as s
    x = torch.from_numpy(np.repeat(obs, 2 * P, axis=0))
    some = np.repeat(valid.argmax(1), P)  # a valid pixel of each state
    every = np.tile(np.arange(P), 6)
    actions = torch.from_numpy(np.stack([np.stack([every, some], 1), np.stack([some, every], 1)], 1)
                               .reshape(6, P, 2, 2).transpose(0, 2, 1, 3).reshape(-1, 2))
    with _raw_heads(net) as raw, torch.no_grad():
        logits = net(x)
    got = log_prob(*logits, actions).double().numpy()
    (raw_p, raw_s), = raw
    big_valid = np.repeat(valid, 2 * P, axis=0)
    ref_p = _reference(raw_p, _log_prior(net), big_valid)
    ref_s = _reference(raw_s, _log_prior(net), big_valid)
    rows = np.arange(len(actions))
    a = actions.numpy()
    ref = ref_p[rows, a[:, 0]] + ref_s[rows, a[:, 1]]
    ok = big_valid[rows, a[:, 0]] & big_valid[rows, a[:, 1]]
    assert ok.sum() > 100 and (~ok).sum() > 100
    np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-5, atol=1e-5)
    # a masked pixel has probability 0: its log-prob is about MASKED_LOGIT (-1e4) below the others
    assert (got[~ok] < -1e3).all() and not torch.exp(torch.from_numpy(got[~ok])).any()
    # the probabilities of each state's valid pixels sum to 1 (the prior's mass on masked pixels moved there)
    probs = torch.softmax(logits[0], -1).double().numpy()
    np.testing.assert_allclose(np.where(big_valid, probs, 0).sum(1), 1.0, rtol=0, atol=1e-6)

    # Without the mask the same weights give the log-softmax over all pixels, which differs from the masked
    # one in every state with a masked pixel (the reference is the same computation with all pixels valid).
    with torch.no_grad():
        free = log_prob(*_twin(net)(x), actions).double().numpy()
    everything = np.ones_like(big_valid)
    free_ref = (_reference(raw_p, _log_prior(net), everything)[rows, a[:, 0]]
                + _reference(raw_s, _log_prior(net), everything)[rows, a[:, 1]])
    np.testing.assert_allclose(free, free_ref, rtol=1e-5, atol=1e-5)
    masked_state = ~np.repeat(valid.all(1), 2 * P)
    assert (np.abs(free - ref)[ok & masked_state] > 1e-3).all()
    assert np.allclose(free[~masked_state], got[~masked_state], rtol=1e-5, atol=1e-5)  # states with no mask


def test_entropy_is_over_the_valid_pixels_only():
    net = _net(seed=2)
    obs = _obs(8, seed=3)
    valid = _valid(obs)
    with _raw_heads(net) as raw, torch.no_grad():
        logits = net(torch.from_numpy(obs))
    (raw_p, raw_s), = raw
    prior = _log_prior(net)
    ref = _entropy_reference(_reference(raw_p, prior, valid)) + _entropy_reference(_reference(raw_s, prior, valid))
    got = entropy(*logits).double().numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    # PPO's log_prob_entropy gives the same entropy (one computation for both)
    actions = torch.zeros((8, 2), dtype=torch.long)
    assert torch.equal(ppo.log_prob_entropy(*logits, actions)[1], entropy(*logits))
    everything = np.ones_like(valid)
    unmasked = (_entropy_reference(_reference(raw_p, prior, everything))
                + _entropy_reference(_reference(raw_s, prior, everything)))
    np.testing.assert_allclose(entropy(*_twin(net)(torch.from_numpy(obs))).detach().double().numpy(), unmasked,
                               rtol=1e-5, atol=1e-5)
    masked_state = ~valid.all(1)
    assert (np.abs(unmasked - ref)[masked_state] > 1e-3).all()
    # the masked entropy's gradient is finite (MASKED_LOGIT is finite: 0 * log 0 terms are 0, not NaN)
    x = torch.from_numpy(obs)
    entropy(*net(x)).sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


# ---- (c): the PPO ratio of the first minibatch, in train_ppo ----------------------------------------------
def test_train_ppo_first_minibatch_ratio_is_exactly_one_under_the_mask(monkeypatch):
    """In train_ppo with the real, masked PolicyNet: the rollout samples valid pixels only; its stored
    log-probs are the masked log-softmax (the independent computation, not the unmasked one); and the first
    minibatch of the first epoch recomputes them bit for bit (ratio exactly 1), entropy over the valid pixels."""
    torch.manual_seed(0)
    policy = _net(seed=4)
    value = ValueNet.for_config(SMALL, "yolo", norm="group")
    calls, firsts = [], []
    real_lpe, real_losses = ppo.log_prob_entropy, ppo.ppo_losses

    def recording_lpe(logits_p, logits_s, actions):
        out = real_lpe(logits_p, logits_s, actions)
        calls.append((torch.is_grad_enabled(), actions.clone(), out[0].detach().clone(), out[1].detach().clone()))
        return out

    def recording_losses(new_logp, old_logp, *args, **kwargs):
        if not firsts:
            firsts.append((new_logp.detach().clone(), old_logp.clone(), len(calls)))
        return real_losses(new_logp, old_logp, *args, **kwargs)

    monkeypatch.setattr(ppo, "log_prob_entropy", recording_lpe)
    monkeypatch.setattr(ppo, "ppo_losses", recording_losses)
    obs_seen = []
    handle = policy.register_forward_pre_hook(lambda module, args: obs_seen.append(args[0].detach().clone()))
    config = ppo.PPOConfig(num_envs=4, num_steps=4, total_steps=16, num_minibatches=2, update_epochs=2,
                           scenario="random", backend="light", seed=0)
    try:
        with _raw_heads(policy) as raw:
            ppo.train_ppo(config, SMALL, policy, value)
    finally:
        handle.remove()
    forwards = list(zip(obs_seen[1:], raw[1:]))  # the first forward is _check_nets' probe (no log-prob)
    rollout = [c for c in calls if not c[0]]
    assert len(rollout) == config.num_steps and len(forwards) >= len(calls)
    prior = _log_prior(policy)
    masked_any = 0
    for (obs, (raw_p, raw_s)), (_, actions, logp, ent) in zip(forwards, calls):
        obs, a = obs.numpy(), actions.numpy()
        valid = _valid(obs)
        rows = np.arange(len(a))
        ref_p, ref_s = _reference(raw_p, prior, valid), _reference(raw_s, prior, valid)
        assert valid[rows, a[:, 0]].all() and valid[rows, a[:, 1]].all()  # no masked pixel is ever used
        np.testing.assert_allclose(logp.double().numpy(), ref_p[rows, a[:, 0]] + ref_s[rows, a[:, 1]],
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(ent.double().numpy(), _entropy_reference(ref_p) + _entropy_reference(ref_s),
                                   rtol=1e-5, atol=1e-5)
        every = np.ones_like(valid)
        unmasked = (_reference(raw_p, prior, every)[rows, a[:, 0]] + _reference(raw_s, prior, every)[rows, a[:, 1]])
        masked_any += int((np.abs(unmasked - logp.double().numpy()) > 1e-3).sum())
    assert masked_any > 0  # the mask changed the stored log-probs: the test sees it
    (new, old, at), = firsts
    assert at == len(rollout) + 1  # the first update minibatch's log-probs, after the rollout's
    assert torch.equal(new, old) and torch.equal((new - old).exp(), torch.ones_like(new))


# ---- (d): the BC loss ignores the logits of masked pixels ----------------------------------------------
@contextlib.contextmanager
def _masked_logits_moved(delta: float):
    """Add ``delta`` (times a fixed pattern) to the raw head outputs of every PolicyNet forward, at the pixels
    at least half outside the site (read from the observation independently of ``mask_outside``), through
    global module hooks, so that nets built inside a training run are moved too. Deterministic: it draws
    nothing from any generator."""
    stash = {}

    def pre(module, args):
        if isinstance(module, PolicyNet):
            outside = args[0][:, 1].flatten(1)
            stash["heads"] = (module.head_p, module.head_s)
            stash["moved"] = (outside >= 0.5) & ~(outside >= 0.5).all(1, keepdim=True)

    def post(module, args, out):
        heads = stash.get("heads", ())
        if any(module is h for h in heads):
            pattern = 1.0 + torch.sin(torch.arange(out.shape[1], dtype=out.dtype))
            return out + delta * pattern * stash["moved"].to(out.dtype)
        return None

    handles = [nn.modules.module.register_module_forward_pre_hook(pre),
               nn.modules.module.register_module_forward_hook(post)]
    try:
        yield
    finally:
        for h in handles:
            h.remove()


def _bc_case():
    net = _net(seed=5)
    obs = torch.from_numpy(_obs(16, seed=6)[2:])  # every state with masked pixels
    valid = _valid(obs.numpy())
    rng = np.random.default_rng(7)
    actions = torch.tensor([[rng.choice(np.flatnonzero(v)), rng.choice(np.flatnonzero(v))] for v in valid])
    return net, obs, actions


def test_bc_loss_and_its_gradient_ignore_the_logits_of_masked_pixels():
    net, obs, actions = _bc_case()
    results = {}
    for name, model in (("masked", net), ("unmasked", _twin(net))):
        for delta in (0.0, 30.0):
            model.zero_grad()
            with _masked_logits_moved(delta):
                loss = bc_loss(*model(obs), actions)
            loss.backward()
            results[name, delta] = loss.detach(), [p.grad.clone() for p in model.parameters()]
    (loss0, grad0), (loss1, grad1) = results["masked", 0.0], results["masked", 30.0]
    assert torch.equal(loss0, loss1) and all(torch.equal(a, b) for a, b in zip(grad0, grad1))
    # the unmasked heads see the change: the test can fail
    (free0, _), (free1, _) = results["unmasked", 0.0], results["unmasked", 30.0]
    assert float(free1 - free0) > 1.0
    # and the masked loss is the cross-entropy over the valid pixels only (the independent computation)
    with _raw_heads(net) as raw, torch.no_grad():
        net(obs)
    (raw_p, raw_s), = raw
    valid, rows, a = _valid(obs.numpy()), np.arange(len(actions)), actions.numpy()
    ref = -(_reference(raw_p, _log_prior(net), valid)[rows, a[:, 0]]
            + _reference(raw_s, _log_prior(net), valid)[rows, a[:, 1]]).mean()
    assert float(loss0) == pytest.approx(ref, rel=1e-5, abs=1e-5)


def _snp_dataset(path):
    from agpnet_taichi.env.dataset import write_dataset
    from agpnet_taichi.experiments.rollout import run_episodes

    cfg = EnvConfig(max_actions=3)
    episodes = run_episodes("snp", "init", 2, seed=0, config=cfg, backend="light", arch="cpu")
    episodes += run_episodes("snp", "edge", 2, seed=100, config=cfg, backend="light", arch="cpu")
    return str(write_dataset(path, episodes, cfg))


@pytest.mark.parametrize("algo, steps", [("bc", 3), ("rl+bc", 8)])
def test_training_runs_ignore_the_logits_of_masked_pixels(tmp_path, algo, steps):
    """``agpnet train`` (bc: ``_train_bc``; rl+bc: the PPO rollout, update and BC loss) with the masked pixels'
    raw logits moved ends with the same weights, bit for bit; with --no-outside-mask it does not."""
    from agpnet_taichi.cli import main
    from agpnet_taichi.policies.checkpoint import load_checkpoint

    dataset = _snp_dataset(tmp_path / "snp.npz")
    flags = ["--backend", "light", "--arch", "cpu", "--max-actions", "3", "--dataset", dataset,
             "--batch-size", "8", "--holdout", "0", "--num-envs", "2", "--num-steps", "4",
             "--num-minibatches", "2", "--update-epochs", "1", "--norm", "group"]
    digests = {}
    for mask in ([], ["--no-outside-mask"]):
        for delta in (0.0, 30.0):
            out = tmp_path / f"{algo}-{len(mask)}-{delta:g}".replace("+", "_")
            with _masked_logits_moved(delta):
                assert main(["train", "--algo", algo, "--total-steps", str(steps), "--out", str(out),
                             *flags, *mask]) == 0
            digests[bool(mask), delta] = load_checkpoint(out / "checkpoint.pt")[1]["sha256"]
    assert digests[False, 0.0] == digests[False, 30.0]
    assert digests[True, 0.0] != digests[True, 30.0]
