"""The learners' networks: shapes of every policy/value pairing, the Gaussian prior, the init, the size bound,
and the action-distribution helpers."""

import math

import numpy as np
import pytest
import torch

from agpnet_taichi.env import EnvConfig
from agpnet_taichi.policies.networks import (MASKED_LOGIT, VARIANTS, GaussianPrior, PolicyNet, ValueNet, dozer_pixels,
                                             entropy, log_prob, mask_outside, mode, parameter_count, sample)
from agpnet_taichi.sim.observation import ObservationConfig, world_to_pixel

CFG = EnvConfig()
OBS = CFG.observation.shape  # (2, 24, 24)
P = CFG.observation.pixels


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _obs(b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand((b, *OBS), generator=g) * 2 - 1
    x[:, 1] = 0.0  # every pixel inside the site: the outside mask has its own test
    return x


@pytest.mark.parametrize("pv", [(p, v) for p in VARIANTS for v in VARIANTS])
def test_shapes_of_every_pairing(pv):
    pol, val = PolicyNet.for_config(CFG, pv[0]), ValueNet.for_config(CFG, pv[1])
    assert OBS == (2, 24, 24) and P == 576
    x = _obs(4)
    lp, ls = pol(x)
    v = val(x)
    assert lp.shape == ls.shape == (4, P) and lp.dtype == torch.float32 and v.shape == (4,)
    assert torch.isfinite(lp).all() and torch.isfinite(ls).all() and torch.isfinite(v).all()
    (lp.logsumexp(-1).sum() + ls.logsumexp(-1).sum() + v.sum()).backward()  # gradients flow through both
    assert all(p.grad is not None for p in pol.parameters()) and all(p.grad is not None for p in val.parameters())
    assert pol(x[:1])[0].shape == (1, P)  # a single observation: eval-style batch of one
    with pytest.raises(ValueError, match=r"obs must be a float32 tensor of shape \(B, \*\(2, 24, 24\)\)"):
        pol(torch.zeros(1, 2, 16, 16))


def test_parameter_counts_are_modest():
    counts = {v: parameter_count(PolicyNet.for_config(CFG, v)) for v in VARIANTS}
    assert counts["yolo"] < 500_000  # measured 393,728: a checkpoint of about 1.6 MB
    assert counts["resnet"] < 1_100_000  # measured 996,224
    assert parameter_count(ValueNet.for_config(CFG, "yolo")) < parameter_count(ValueNet.for_config(CFG, "resnet"))


def test_prior_peaks_at_the_dozer_and_narrows_with_lambda():
    obs_cfg = CFG.observation
    dozer = dozer_pixels(obs_cfg)
    assert dozer == (18.0, 12.0)  # 0.75 * 24 rows, the centre column: a pixel corner
    # the dozer's own pixel, as the env's geometry puts it (world_to_pixel at the pose itself)
    pose = np.array([[3.0, 3.0, 0.3]])
    own = int(world_to_pixel(pose, pose[:, :2], obs_cfg, CFG.sim.cell_size)[0])
    drops = []
    for lam in (1, 2, 3, 4):
        prior = GaussianPrior(obs_cfg.pixel_grid, dozer, lam)
        lp = prior.log_prior
        assert lp.shape == (P,) and math.isclose(float(lp.exp().sum()), 1.0, rel_tol=1e-5)
        peak = torch.flatten(torch.nonzero(lp >= lp.max() - 1e-6))
        assert own in peak.tolist() and sorted(peak.tolist()) == [17 * 24 + 11, 17 * 24 + 12, 18 * 24 + 11, own]
        # log-prior difference between a pixel at distance d and the peak: -(d^2 - d0^2) / (2 sigma^2)
        sigma = 0.5 * math.hypot(24, 24) / lam
        assert math.isclose(prior.sigma, sigma)
        far = 2 * 24 + 12  # row 2, column 12: 15.5 rows ahead of the dozer, 0.5 across
        expected = -((15.5 ** 2 + 0.5 ** 2) - (0.5 ** 2 + 0.5 ** 2)) / (2 * sigma ** 2)
        assert math.isclose(float(lp[far] - lp[own]), expected, rel_tol=1e-5)
        drops.append(float(lp[own] - lp[far]))
    # the width (sigma) scales with 1 / lambda, so the log-prior's fall-off between two pixels with lambda^2
    assert all(math.isclose(drops[k] / drops[0], (k + 1) ** 2, rel_tol=1e-5) for k in range(4))


def test_prior_is_in_forward_and_the_same_in_train_and_eval():
    torch.manual_seed(0)
    net = PolicyNet.for_config(CFG, "yolo", lambda_sigma=3)
    x = _obs(8)
    prior = net.prior.log_prior
    # with the heads near zero at init, the logits are the prior plus a small term
    lp, ls = net(x)
    assert float((lp - prior).abs().max().detach()) < 1.0 and float((ls - prior).abs().max().detach()) < 1.0
    # the prior's contribution is identical in both modes: remove it, compare with the heads' raw outputs
    for training in (True, False):
        net.train(training)
        with torch.no_grad():
            h = net.hidden(net.encoder(x))
            raw_p, raw_s = net.head_p(h), net.head_s(h)
            lp, ls = net(x)
        assert torch.allclose(lp - raw_p, prior.expand_as(lp), atol=1e-6)
        assert torch.allclose(ls - raw_s, prior.expand_as(ls), atol=1e-6)
    assert "prior.log_prior" not in net.state_dict()  # rebuilt from the arguments, never loaded stale
    # group norm: the whole forward is the same in train and eval mode
    gnet = PolicyNet.for_config(CFG, "resnet", norm="group")
    gnet.train()
    a = gnet(x)[0].detach()
    gnet.eval()
    assert torch.allclose(a, gnet(x)[0].detach(), atol=1e-6)


def test_orthogonal_init_gains():
    torch.manual_seed(1)
    net, val = PolicyNet.for_config(CFG, "yolo"), ValueNet.for_config(CFG, "resnet")

    def gain(w):  # an orthogonal matrix times g has every singular value equal to g
        s = torch.linalg.svdvals(w.detach().flatten(1))
        assert float(s.max() / s.min()) < 1 + 1e-4
        return float(s.mean())

    assert math.isclose(gain(net.head_p.weight), 0.01, rel_tol=1e-4)
    assert math.isclose(gain(net.head_s.weight), 0.01, rel_tol=1e-4)
    assert math.isclose(gain(val.head.weight), 1.0, rel_tol=1e-4)
    assert math.isclose(gain(net.hidden[0].weight), math.sqrt(2), rel_tol=1e-4)
    assert math.isclose(gain(net.encoder.embed[0].weight), math.sqrt(2), rel_tol=1e-4)
    assert math.isclose(gain(val.encoder.stack[2].conv1.weight), math.sqrt(2), rel_tol=1e-4)
    assert not net.head_p.bias.detach().any() and not val.head.bias.detach().any()


def test_outside_mask_gives_pixels_at_least_half_outside_probability_zero():
    torch.manual_seed(0)
    x = _obs(3).abs()
    x[:, 1] = 0.0
    x[0, 1, 12:] = 1.0  # the lower half, with the dozer's pixel, wholly outside
    x[0, 1, 10:12] = 0.5  # half outside: the centre may lie outside
    x[1, 1, 12:] = 0.25  # a quarter outside: the centre lies inside, still a possible action
    x[2, 1] = 1.0  # nothing left: unmasked
    net = PolicyNet.for_config(CFG, "yolo", norm="group")
    free = PolicyNet.for_config(CFG, "yolo", norm="group", outside_mask=False)
    free.load_state_dict(net.state_dict())
    out = x[:, 1].flatten(1) >= 0.5
    assert int(out[0].sum()) == 14 * 24
    lp, ls = net(x)
    fp, fs = free(x)
    for masked, raw in ((lp, fp), (ls, fs)):
        assert torch.equal(masked[0][out[0]], torch.full((int(out[0].sum()),), MASKED_LOGIT))
        assert torch.equal(masked[0][~out[0]], raw[0][~out[0]]) and torch.equal(masked[1:], raw[1:])
        assert float(torch.softmax(masked[0].detach(), -1)[out[0]].sum()) == 0.0
    # the masked distribution stays finite: entropy and log-probs, and their gradients, have no NaN
    h = entropy(lp, ls)
    a = sample(lp, ls, [np.random.default_rng(0)] * len(lp))
    assert not out[0, a[0]].any()
    (h.sum() - log_prob(lp, ls, a).sum()).backward()
    assert torch.isfinite(h).all() and all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    assert float(h[0].detach()) < float(entropy(fp, fs)[0].detach())
    # the stricter act-time mask also takes out the pixels partly outside
    strict = mask_outside(fp, x, wholly_inside=True)
    assert (strict[1].view(24, 24)[12:] == MASKED_LOGIT).all() and torch.equal(strict[2], fp[2])
    assert net.constructor_args()["outside_mask"] and not free.constructor_args()["outside_mask"]
    with pytest.raises(ValueError, match="outside_mask must be a bool"):
        PolicyNet.for_config(CFG, outside_mask=1)
    with pytest.raises(ValueError, match="outside_mask needs observation channel 1"):
        PolicyNet((1, 24, 24), P)
    with pytest.raises(ValueError, match="obs must hold one pixel per logit"):
        mask_outside(fp[:, :10], x)


def test_outside_mask_takes_out_every_pixel_whose_centre_the_env_fails():
    # 400 random poses on the default site (any yaw, the view often over the edge): the env fails an action whose
    # pixel centre lies outside (env.GradingCore.step); every such pixel is masked, and few possible ones are
    from agpnet_taichi.sim.observation import observe_numpy, pixel_centres

    o, sim = CFG.observation, CFG.sim
    (rows, cols), (width, height) = sim.shape, sim.extent
    rng = np.random.default_rng(0)
    b = 400
    poses = np.column_stack([rng.uniform(0, width, b), rng.uniform(0, height, b), rng.uniform(-math.pi, math.pi, b)])
    flat = np.zeros((b, rows, cols), np.int32)
    obs = torch.from_numpy(observe_numpy(flat, flat, poses, o, sim.cell_size, sim.quantum))
    centres = pixel_centres(poses, np.tile(np.arange(P), (b, 1)), o, sim.cell_size)
    fails = torch.from_numpy((centres[..., 0] < 0) | (centres[..., 0] > width) | (centres[..., 1] < 0)
                             | (centres[..., 1] > height))
    masked = mask_outside(torch.zeros(b, P), obs) == MASKED_LOGIT
    assert int(fails.sum()) > 100000  # the views reach far outside
    assert bool(masked[fails].all())
    assert int((masked & ~fails).sum()) < 0.01 * int((~fails).sum())  # corner pixels with the centre inside


def test_bad_arguments_are_refused():
    for lam in (0.5, 4.5, float("nan"), True, "3"):
        with pytest.raises(ValueError, match=r"lambda_sigma must be a number in \[1, 4\]"):
            PolicyNet.for_config(CFG, "yolo", lambda_sigma=lam)
        with pytest.raises(ValueError, match=r"lambda_sigma must be a number in \[1, 4\]"):
            GaussianPrior((24, 24), (18, 12), lam)
    with pytest.raises(ValueError, match="variant must be one of"):
        PolicyNet(OBS, P, "vgg")
    with pytest.raises(ValueError, match="variant must be one of"):
        ValueNet(OBS, "vgg")
    with pytest.raises(ValueError, match=r"pixels must be rows \* cols"):
        PolicyNet(OBS, 100)
    with pytest.raises(ValueError, match="obs_shape must be three integers"):
        PolicyNet((24, 24), 576)
    with pytest.raises(ValueError, match="norm must be one of"):
        ValueNet(OBS, "yolo", norm="layer")
    with pytest.raises(ValueError, match="dozer must be two numbers"):
        GaussianPrior((24, 24), (30, 12), 3)


def test_other_views_and_dozer_rows():
    cfg = ObservationConfig(view=(128, 64), downsample_log2=3, dozer_row=0.5)
    net = PolicyNet(cfg.shape, cfg.pixels, "resnet", 2, dozer_pixels(cfg))
    assert net(torch.zeros(2, *cfg.shape))[0].shape == (2, 128)
    assert dozer_pixels(cfg) == (8.0, 4.0) and int(net.prior.log_prior.argmax()) == 7 * 8 + 3


def test_distribution_helpers():
    torch.manual_seed(0)
    lp, ls = torch.randn(5, P), torch.randn(5, P)
    rngs = lambda: [np.random.default_rng(3 + r) for r in range(5)]  # noqa: E731
    a = sample(lp, ls, rngs())
    assert a.shape == (5, 2) and a.dtype == torch.int64
    assert torch.equal(a, sample(lp, ls, rngs()))
    assert torch.equal(a[2:3], sample(lp[2:3], ls[2:3], rngs()[2:3]))  # a row's draw ignores the other rows
    expected = torch.distributions.Categorical(logits=lp).log_prob(a[:, 0]) \
        + torch.distributions.Categorical(logits=ls).log_prob(a[:, 1])
    assert torch.allclose(log_prob(lp, ls, a), expected, atol=1e-5)
    h = torch.distributions.Categorical(logits=lp).entropy() + torch.distributions.Categorical(logits=ls).entropy()
    assert torch.allclose(entropy(lp, ls), h, atol=1e-5)
    assert torch.equal(mode(lp, ls), torch.stack([lp.argmax(1), ls.argmax(1)], 1))
    # draws follow the distribution: a peaked head is sampled at its peak
    peaked = torch.full((2, P), -30.0)
    peaked[:, 7] = 0
    assert (sample(peaked, peaked, [np.random.default_rng(0)] * 2)[:, 0] == 7).all()
    # Gumbel-max draws with the softmax's probabilities: 4000 draws of (0.5, 0.3, 0.2) within 4 binomial sigmas
    n, probs = 4000, torch.tensor([0.5, 0.3, 0.2])
    three = torch.full((n, P), -1e9)
    three[:, :3] = probs.log()
    draws = sample(three, three, [np.random.default_rng(5)] * n)
    freq = torch.stack([(draws[:, 0] == k).double().mean() for k in range(3)])
    assert (draws < 3).all() and torch.allclose(freq, probs.double(), atol=4 * math.sqrt(0.25 / n))
    with pytest.raises(ValueError, match=r"actions must be pixel indices in \[0, 576\)"):
        log_prob(lp, ls, torch.full((5, 2), P))
    with pytest.raises(ValueError, match="logits_p and logits_s must be tensors of the same shape"):
        entropy(lp, ls[:, :10])
