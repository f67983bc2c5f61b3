"""CURL (policies/curl.py): the augmentation's shapes, seeding and outside marking, the momentum update, no
gradient into the key encoder, the scope of the gradient (the embedding layer or the whole encoder), and a loss
that falls on a fixed batch."""

import pytest
import torch

from agpnet_taichi.policies.curl import CURL, HeightMapAugment
from agpnet_taichi.policies.networks import Encoder

OBS_SHAPE = (2, 8, 8)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _batch(b=8, seed=0):
    """Observations like the env's: dH in [-1, 1] inside, a border column outside (channel 1 = 1, dH 0)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.zeros(b, *OBS_SHAPE)
    obs[:, 0] = torch.rand(b, 8, 8, generator=g) * 2 - 1
    obs[:, 0, :, -1] = 0.0
    obs[:, 1, :, -1] = 1.0
    return obs


def _curl(seed=0, **kw):
    torch.manual_seed(seed)
    return CURL(Encoder(OBS_SHAPE, "yolo", "group"), feature_dim=16, augment=HeightMapAugment(pad=2, seed=seed),
                **kw)


def test_augment_shapes_seeding_and_outside():
    obs = _batch()
    a, b = HeightMapAugment(pad=2, height_noise=0.05, seed=3), HeightMapAugment(pad=2, height_noise=0.05, seed=3)
    x, y = a(obs), b(obs)
    assert x.shape == obs.shape and x.dtype == obs.dtype
    assert torch.equal(x, y)
    assert not torch.equal(a(obs), x)  # the generator moves on
    assert not torch.equal(HeightMapAugment(pad=2, seed=4)(obs), HeightMapAugment(pad=2, seed=3)(obs))
    # Every pixel is the input shifted, or padding marked outside (channel 0 = 0, channel 1 = 1).
    outside = x[:, 1] == 1
    assert torch.all(x[:, 0][outside] == 0)
    assert torch.all(x.min() >= -1) and torch.all(x.max() <= 1)
    assert outside.sum() > (obs[:, 1] == 1).sum()  # some views shifted in padding


def test_augment_is_a_pure_shift_without_noise():
    obs = _batch(4)
    aug = HeightMapAugment(pad=3, seed=0)
    state = aug.generator.get_state()
    out = aug(obs)
    aug.generator.set_state(state)
    dy, dx = (torch.randint(0, 7, (4,), generator=aug.generator) for _ in range(2))
    for i in range(4):
        sy, sx = int(dy[i]) - 3, int(dx[i]) - 3  # the view moved by (sy, sx): out[r, c] = obs[r + sy, c + sx]
        for r in range(8):
            for c in range(8):
                rr, cc = r + sy, c + sx
                want = obs[i, :, rr, cc] if 0 <= rr < 8 and 0 <= cc < 8 else torch.tensor([0.0, 1.0])
                assert torch.equal(out[i, :, r, c], want)
    assert torch.equal(HeightMapAugment(pad=0)(obs), obs)


def test_height_noise_only_inside():
    obs = _batch(4)
    out = HeightMapAugment(pad=0, height_noise=0.1, seed=1)(obs)
    inside = obs[:, 1] == 0
    assert torch.equal(out[:, 1], obs[:, 1])
    assert torch.equal(out[:, 0][~inside], obs[:, 0][~inside])
    assert not torch.equal(out[:, 0][inside], obs[:, 0][inside])
    delta = (out[:, 0] - obs[:, 0])[inside & (obs[:, 0].abs() < 0.5)]
    assert delta.abs().max() < 0.5


def test_update_key_is_exact_ema():
    curl = _curl(momentum=0.9)
    with torch.no_grad():
        for p in curl.encoder.parameters():
            p.add_(0.1)
    keys = [p.clone() for key, _ in curl.pairs() for p in key.parameters()]
    queries = [p.clone() for _, query in curl.pairs() for p in query.parameters()]
    curl.update_key()
    after = [p for key, _ in curl.pairs() for p in key.parameters()]
    assert len(after) == len(keys) > 0
    for k0, q, k1 in zip(keys, queries, after):
        assert torch.equal(k1, 0.9 * k0 + (1 - 0.9) * q)


@pytest.mark.parametrize("scope", ["embedding", "encoder"])
def test_key_gets_no_gradient_and_query_does(scope):
    curl = _curl(scope=scope)
    curl.loss(_batch()).backward()
    for key, query in curl.pairs():
        assert all(not p.requires_grad and p.grad is None for p in key.parameters())
    for p in [*curl.projection.parameters(), *curl.encoder.embed.parameters()]:
        assert p.grad is not None and p.grad.abs().sum() > 0
    assert curl.W.grad is not None and curl.W.grad.abs().sum() > 0
    stack = list(curl.encoder.stack.parameters())
    assert stack
    if scope == "embedding":  # the stack is in the query pass, but this loss leaves it alone
        assert all(p.grad is None for p in stack)
    else:
        assert all(p.grad is not None for p in stack) and sum(p.grad.abs().sum() for p in stack) > 0


def test_embedding_scope_has_the_encoders_forward():
    """The query pass with the stack's parameters detached computes what the encoder computes."""
    curl, obs = _curl(), _batch()
    assert curl.scope == "embedding"
    torch.testing.assert_close(curl.query_features(obs), curl.encoder(obs), rtol=0, atol=0)


def test_embedding_scope_gradient_equals_the_full_one_on_the_embedding():
    """Detaching the stack's parameters changes no gradient of the embedding's (only the stack's are cut)."""
    grads = {}
    for scope in ("embedding", "encoder"):
        curl = _curl(seed=5, scope=scope)
        curl.augment.generator.manual_seed(9)
        curl.loss(_batch()).backward()
        grads[scope] = [p.grad for p in curl.encoder.embed.parameters()]
    for a, b in zip(grads["embedding"], grads["encoder"]):
        torch.testing.assert_close(a, b)


def _piles(b, seed, n=16):
    """Smooth piles at random places (three each) on an n x n view with its last column outside."""
    g = torch.Generator().manual_seed(seed)
    r, c = torch.meshgrid(torch.arange(n * 1.0), torch.arange(n * 1.0), indexing="ij")
    obs = torch.zeros(b, 2, n, n)
    for i in range(b):
        for _ in range(3):
            y, x = torch.rand(2, generator=g) * n
            obs[i, 0] += 0.8 * torch.exp(-((r - y) ** 2 + (c - x) ** 2) / 4)
    obs[:, 0] -= 0.1
    obs[:, 0, :, -1], obs[:, 1, :, -1] = 0.0, 1.0
    return obs.clamp(-1, 1)


@pytest.mark.parametrize("scope, ratio", [("encoder", 0.5), ("embedding", 0.6)])
def test_loss_falls_on_a_fixed_batch(scope, ratio):
    """50 Adam steps on 16 fixed 16 x 16 observations, new views each step: the positives win. Measured (torch
    2.13, CPU): 3.32 -> 0.90 training the whole encoder, 3.30 -> 1.44 training the embedding alone (0.57 after
    100 steps)."""
    torch.manual_seed(1)
    curl = CURL(Encoder((2, 16, 16), "yolo", "group"), feature_dim=16, augment=HeightMapAugment(pad=1, seed=1),
                scope=scope)
    stack = [p.detach().clone() for p in curl.encoder.stack.parameters()]
    obs = _piles(16, seed=1)
    optimizer = torch.optim.Adam(curl.parameters(), lr=1e-3)
    losses = []
    for _ in range(50):
        loss = curl.loss(obs)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        curl.update_key()
        losses.append(loss.item())
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert first > 2.0  # about log(16) = 2.77 or above at first
    assert last < ratio * first, losses
    unchanged = [torch.equal(a, b) for a, b in zip(stack, curl.encoder.stack.parameters())]
    assert all(unchanged) if scope == "embedding" else not any(unchanged)


@pytest.mark.parametrize("kwargs, name", [({"pad": -1}, "pad"), ({"pad": 1.5}, "pad"),
                                          ({"height_noise": -0.1}, "height_noise"), ({"seed": -1}, "seed")])
def test_augment_validation(kwargs, name):
    with pytest.raises(ValueError, match=name):
        HeightMapAugment(**kwargs)


@pytest.mark.parametrize("kwargs, name", [({"momentum": 1.0}, "momentum"), ({"momentum": -0.1}, "momentum"),
                                          ({"feature_dim": 0}, "feature_dim"), ({"augment": "crop"}, "augment"),
                                          ({"scope": "stack"}, "scope must be one of"),
                                          ({"scope": None}, "scope must be one of")])
def test_curl_validation(kwargs, name):
    with pytest.raises(ValueError, match=name):
        CURL(Encoder(OBS_SHAPE, "yolo", "group"), **kwargs)
    with pytest.raises(ValueError, match="encoder"):
        CURL(torch.nn.Linear(2, 2))


def test_embedding_scope_needs_embed_and_stack():
    class Flat(torch.nn.Module):
        features = 8

        def __init__(self):
            super().__init__()
            self.net = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(2 * 8 * 8, 8))

        def forward(self, obs):
            return self.net(obs)

    with pytest.raises(ValueError, match="embed and .stack"):
        CURL(Flat())
    curl = CURL(Flat(), feature_dim=4, scope="encoder")
    curl.loss(_batch()).backward()
    assert all(p.grad is not None for p in curl.encoder.parameters())


def test_loss_validation():
    curl = _curl()
    with pytest.raises(ValueError, match="obs"):
        curl.loss(_batch(1))
    with pytest.raises(ValueError, match="obs"):
        curl.loss(_batch().double())
