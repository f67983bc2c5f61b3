"""The policy and value networks of the learners (the paper's section III-F), and the Gaussian prior.

Both networks read the float32 observation (B, C, rows, cols). An encoder, an embedding conv followed by a
conv stack, turns it into a feature map an eighth of the view's side (3 x 3 for 24 x 24 pixels); a fully
connected layer follows. The
encoder comes in two variants (the paper's Table II pairs them as P/V in r/Y):

- ``"yolo"``: YOLO-lite-like, narrow: 3x3 conv + norm + ReLU stages with 2x2 max-pooling;
- ``"resnet"``: ResNet18-like: four stages of two basic residual blocks, narrower than torchvision's.

``PolicyNet`` has two heads, p (where the push ends) and s (where the next push starts), each a linear layer
from the shared hidden layer to the P = rows * cols pixels of the view: (B, P) logits. A fully connected head
can give every pixel its own weights; the view is ego-centric, so a pixel's place relative to the dozer
matters as much as what lies there, and a conv map up-sampled from the coarse feature map could not name a
single 40 cm pixel. ``GaussianPrior`` (the paper's "Gaussian layer") is added to both heads' logits inside
``forward``, so the rollout and the update see the same distribution. So is the outside mask
(``mask_outside``): a pixel at least half outside the site gets probability 0, since an action whose pixel
centre lies outside fails, and such a centre lies in such a pixel.

``sample``, ``log_prob``, ``entropy``, ``log_prob_entropy`` and ``mode`` treat the two heads as independent
categoricals: the joint action (p, s) has log-prob log pi(p) + log pi(s) and entropy H(p) + H(s). Every learner
reads the heads through ``forward``, so the rollout's sampling, the PPO update's log-probs and entropy and the
BC loss all see the same masked distribution: the masked pixels have probability 0, and the log-probs and the
entropy are over the valid pixels only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from agpnet_taichi.sim.observation import ObservationConfig

from ..checks import is_int, is_number

VARIANTS = ("yolo", "resnet")
"""Encoder variants: YOLO-lite-like and ResNet18-like."""
NORMS = ("batch", "group")
"""Normalization after each conv. ``"batch"`` (BatchNorm) is the paper's; ``"group"`` (GroupNorm) gives the
same output in train and eval mode, for on-policy learners whose rollout and update must agree."""
LAMBDA_SIGMA_RANGE = (1.0, 4.0)
"""The prior's sigma factor: the paper tries 1, 2, 3 and 4 (its best is 3)."""
EMBED_CHANNELS = 16
YOLO_WIDTHS = (32, 64, 128)
"""Channels of the YOLO-lite stages after the embedding (each halves the map)."""
RESNET_WIDTHS = (16, 32, 64, 128)
"""Channels of the ResNet stages (torchvision's ResNet18 has 64, 128, 256, 512); strides 1, 2, 2, 2."""
HIDDEN = 128
"""Units of the fully connected layer between the encoder and the heads."""
HIDDEN_GAIN, POLICY_GAIN, VALUE_GAIN = math.sqrt(2.0), 0.01, 1.0
"""Orthogonal init gains: hidden layers, the policy heads (near-uniform logits, so the prior rules at first),
the value head."""
OUTSIDE_CHANNEL = 1
"""The observation channel holding each pixel's fraction of samples outside the site (``observation``)."""
HALF_OUTSIDE = 0.5
"""``mask_outside`` masks the pixels with at least this fraction of their samples outside the site."""
MASKED_LOGIT = -1.0e4
"""The logit of a masked pixel: its probability underflows to 0 in float32, and it stays finite, so the
entropy's 0 * log 0 terms are 0, not NaN."""


def _check_obs_shape(obs_shape) -> tuple[int, int, int]:
    try:
        shape = tuple(obs_shape)
    except TypeError:
        shape = ()
    if not (len(shape) == 3 and all(is_int(v) and 1 <= v <= 4096 for v in shape)):
        raise ValueError(f"obs_shape must be three integers (channels, rows, cols) in [1, 4096], got {obs_shape!r}")
    return tuple(int(v) for v in shape)


def _check_choice(value, choices: Sequence[str], name: str) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return value


def check_lambda_sigma(value) -> float:
    """``value`` as a float, or a ValueError naming the accepted range."""
    lo, hi = LAMBDA_SIGMA_RANGE
    if not (is_number(value) and lo <= value <= hi):
        raise ValueError(f"lambda_sigma must be a number in [{lo:g}, {hi:g}], got {value!r}")
    return float(value)


def dozer_pixels(observation) -> tuple[float, float]:
    """The dozer's reference point in pixel units of the down-sampled view of ``observation`` (an
    ``ObservationConfig``): ``dozer_view / block``. Pixel (R, C) spans [R, R + 1) x [C, C + 1) there."""
    r0, c0 = observation.dozer_view
    return r0 / observation.block, c0 / observation.block


# --------------------------------------------------------------------------------------------------------------
# The prior


class GaussianPrior(nn.Module):
    """A fixed log-prior over the P = rows * cols pixels favouring those near the dozer (the paper's Gaussian
    masking): log N(centre of pixel k; dozer, sigma^2 I), normalized over the pixels, with sigma = the view's
    half-diagonal in pixels / ``lambda_sigma``. Added to logits, it multiplies the head's softmax by the
    Gaussian; lambda_sigma = 1 barely restricts the choice, 4 masks out the far pixels.

    ``grid`` is (rows, cols) and ``dozer`` the reference point (row, col) in pixel units (``dozer_pixels``).
    The prior is a buffer rebuilt from these arguments (not stored in state dicts), so a network cannot carry
    a stale one."""

    def __init__(self, grid, dozer, lambda_sigma: float = 3.0):
        super().__init__()
        try:
            g = tuple(grid)
        except TypeError:
            g = ()
        if not (len(g) == 2 and all(is_int(v) and 1 <= v <= 4096 for v in g)):
            raise ValueError(f"grid must be two integers (rows, cols) in [1, 4096], got {grid!r}")
        try:
            d = tuple(dozer)
        except TypeError:
            d = ()
        if not (len(d) == 2 and all(is_number(v) for v in d) and 0 <= d[0] <= g[0] and 0 <= d[1] <= g[1]):
            raise ValueError(f"dozer must be two numbers (row, col) in pixel units within [0, {g[0] if g else '?'}]"
                             f" x [0, {g[1] if len(g) == 2 else '?'}], got {dozer!r}")
        lam = check_lambda_sigma(lambda_sigma)
        self.grid = (int(g[0]), int(g[1]))
        self.dozer = (float(d[0]), float(d[1]))
        self.lambda_sigma = lam
        rows, cols = self.grid
        self.sigma = 0.5 * math.hypot(rows, cols) / lam
        r = torch.arange(rows, dtype=torch.float64) + 0.5 - self.dozer[0]
        c = torch.arange(cols, dtype=torch.float64) + 0.5 - self.dozer[1]
        log_p = -(r[:, None] ** 2 + c[None, :] ** 2) / (2 * self.sigma ** 2)
        log_p = (log_p - torch.logsumexp(log_p.flatten(), 0)).flatten()
        self.register_buffer("log_prior", log_p.to(torch.float32), persistent=False)

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        return logits + self.log_prior

    def extra_repr(self) -> str:
        return f"grid={self.grid}, dozer={self.dozer}, lambda_sigma={self.lambda_sigma:g}, sigma={self.sigma:.3f}"


# --------------------------------------------------------------------------------------------------------------
# Encoders


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    return nn.GroupNorm(min(8, channels), channels)


def _conv(cin: int, cout: int, norm: str, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), _norm(norm, cout), nn.ReLU(inplace=True)]


class BasicBlock(nn.Module):
    """ResNet's basic block: two 3x3 convs and a shortcut (a strided 1x1 conv where the shape changes)."""

    def __init__(self, cin: int, cout: int, stride: int, norm: str):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.norm1 = _norm(norm, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.norm2 = _norm(norm, cout)
        self.shortcut = nn.Identity() if stride == 1 and cin == cout else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride=stride, bias=False), _norm(norm, cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)), inplace=True)
        return F.relu(self.norm2(self.conv2(y)) + self.shortcut(x), inplace=True)


class Encoder(nn.Module):
    """The embedding conv (``embed``, full resolution: what a contrastive loss would train) and the conv stack
    (``stack``), which halves the map three times: (B, C, rows, cols) -> (B, width, ceil(rows / 8),
    ceil(cols / 8)), flattened to (B, ``features``)."""

    def __init__(self, obs_shape, variant: str = "yolo", norm: str = "batch"):
        super().__init__()
        c, rows, cols = _check_obs_shape(obs_shape)
        _check_choice(variant, VARIANTS, "variant")
        _check_choice(norm, NORMS, "norm")
        self.embed = nn.Sequential(*_conv(c, EMBED_CHANNELS, norm))
        layers: list[nn.Module] = []
        if variant == "yolo":
            cin = EMBED_CHANNELS
            for cout in YOLO_WIDTHS:
                layers += [nn.MaxPool2d(2, ceil_mode=True), *_conv(cin, cout, norm)]
                cin = cout
            width = YOLO_WIDTHS[-1]
        else:
            cin = EMBED_CHANNELS
            for k, cout in enumerate(RESNET_WIDTHS):
                stride = 1 if k == 0 else 2
                layers += [BasicBlock(cin, cout, stride, norm), BasicBlock(cout, cout, 1, norm)]
                cin = cout
            width = RESNET_WIDTHS[-1]
        self.stack = nn.Sequential(*layers)
        h, w = rows, cols
        for _ in range(3):  # max-pool with ceil_mode and a stride-2 3x3 conv with padding 1 both give ceil(n / 2)
            h, w = -(-h // 2), -(-w // 2)
        self.map_shape = (width, h, w)
        self.features = width * h * w

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.stack(self.embed(obs)).flatten(1)


def _init_orthogonal(module: nn.Module) -> None:
    """Orthogonal weights with the hidden gain and zero biases for every conv and linear layer."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            nn.init.orthogonal_(m.weight, HIDDEN_GAIN)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def _check_obs(obs: torch.Tensor, obs_shape: tuple[int, int, int]) -> None:
    if not isinstance(obs, torch.Tensor) or obs.ndim != 4 or tuple(obs.shape[1:]) != obs_shape \
            or obs.dtype != torch.float32:
        got = f"{obs.dtype} {tuple(obs.shape)}" if isinstance(obs, torch.Tensor) else type(obs).__name__
        raise ValueError(f"obs must be a float32 tensor of shape (B, *{obs_shape}), got {got}")


# --------------------------------------------------------------------------------------------------------------
# Networks


class PolicyNet(nn.Module):
    """pi(p, s | obs): encoder, a hidden layer, and two heads of (B, P) logits with the Gaussian prior added.

    ``pixels`` must be rows * cols of ``obs_shape``; ``dozer`` is the reference point in pixel units (default:
    ``ObservationConfig``'s default ``dozer_row`` on the centre column; ``for_config`` takes it from the
    config). ``constructor_args()`` returns the arguments as plain types, for checkpoints."""

    def __init__(self, obs_shape, pixels: int, variant: str = "yolo", lambda_sigma: float = 3.0, dozer=None,
                 norm: str = "batch", hidden: int = HIDDEN, outside_mask: bool = True):
        super().__init__()
        shape = _check_obs_shape(obs_shape)
        if not isinstance(outside_mask, bool):
            raise ValueError(f"outside_mask must be a bool, got {outside_mask!r}")
        if outside_mask and shape[0] <= OUTSIDE_CHANNEL:
            raise ValueError(f"outside_mask needs observation channel {OUTSIDE_CHANNEL} (the outside fraction), "
                             f"but obs_shape {shape} has {shape[0]} channel(s)")
        if not (is_int(pixels) and pixels == shape[1] * shape[2]):
            raise ValueError(f"pixels must be rows * cols of obs_shape {shape} = {shape[1] * shape[2]}, got "
                             f"{pixels!r}")
        _check_choice(variant, VARIANTS, "variant")
        _check_choice(norm, NORMS, "norm")
        lam = check_lambda_sigma(lambda_sigma)
        if not (is_int(hidden) and 1 <= hidden <= 65536):
            raise ValueError(f"hidden must be an integer in [1, 65536], got {hidden!r}")
        if dozer is None:
            dozer = (ObservationConfig().dozer_row * shape[1], shape[2] / 2)
        self.prior = GaussianPrior(shape[1:], dozer, lam)
        self.obs_shape, self.pixels, self.variant, self.norm = shape, int(pixels), variant, norm
        self.lambda_sigma, self.dozer, self.hidden_units = lam, self.prior.dozer, int(hidden)
        self.outside_mask = outside_mask
        self.encoder = Encoder(shape, variant, norm)
        self.hidden = nn.Sequential(nn.Linear(self.encoder.features, self.hidden_units), nn.ReLU(inplace=True))
        self.head_p = nn.Linear(self.hidden_units, self.pixels)
        self.head_s = nn.Linear(self.hidden_units, self.pixels)
        _init_orthogonal(self)
        for head in (self.head_p, self.head_s):
            nn.init.orthogonal_(head.weight, POLICY_GAIN)

    @classmethod
    def for_config(cls, env_config, variant: str = "yolo", lambda_sigma: float = 3.0, norm: str = "batch",
                   hidden: int = HIDDEN, outside_mask: bool = True) -> PolicyNet:
        """The policy for environments built with ``env_config`` (an ``EnvConfig``): its observation shape, its
        pixels and where the dozer sits in its view."""
        obs = env_config.observation
        return cls(obs.shape, obs.pixels, variant, lambda_sigma, dozer_pixels(obs), norm, hidden, outside_mask)

    def constructor_args(self) -> dict:
        return {"obs_shape": list(self.obs_shape), "pixels": self.pixels, "variant": self.variant,
                "lambda_sigma": self.lambda_sigma, "dozer": list(self.dozer), "norm": self.norm,
                "hidden": self.hidden_units, "outside_mask": self.outside_mask}

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits_p, logits_s), each (B, P), prior included, and with ``outside_mask`` the pixels at least
        half outside the site masked."""
        _check_obs(obs, self.obs_shape)
        h = self.hidden(self.encoder(obs))
        lp, ls = self.prior(self.head_p(h)), self.prior(self.head_s(h))
        if self.outside_mask:
            lp, ls = mask_outside(lp, obs), mask_outside(ls, obs)
        return lp, ls


class ValueNet(nn.Module):
    """V(obs): encoder, a hidden layer and a linear output, (B,)."""

    def __init__(self, obs_shape, variant: str = "resnet", norm: str = "batch", hidden: int = HIDDEN):
        super().__init__()
        shape = _check_obs_shape(obs_shape)
        _check_choice(variant, VARIANTS, "variant")
        _check_choice(norm, NORMS, "norm")
        if not (is_int(hidden) and 1 <= hidden <= 65536):
            raise ValueError(f"hidden must be an integer in [1, 65536], got {hidden!r}")
        self.obs_shape, self.variant, self.norm, self.hidden_units = shape, variant, norm, int(hidden)
        self.encoder = Encoder(shape, variant, norm)
        self.hidden = nn.Sequential(nn.Linear(self.encoder.features, self.hidden_units), nn.ReLU(inplace=True))
        self.head = nn.Linear(self.hidden_units, 1)
        _init_orthogonal(self)
        nn.init.orthogonal_(self.head.weight, VALUE_GAIN)

    @classmethod
    def for_config(cls, env_config, variant: str = "resnet", norm: str = "batch", hidden: int = HIDDEN) -> ValueNet:
        return cls(env_config.observation.shape, variant, norm, hidden)

    def constructor_args(self) -> dict:
        return {"obs_shape": list(self.obs_shape), "variant": self.variant, "norm": self.norm,
                "hidden": self.hidden_units}

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        _check_obs(obs, self.obs_shape)
        return self.head(self.hidden(self.encoder(obs))).squeeze(-1)


NETWORKS = {"PolicyNet": PolicyNet, "ValueNet": ValueNet}
"""The classes a checkpoint may name."""


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


# --------------------------------------------------------------------------------------------------------------
# The action distribution


def _check_logits(logits_p: torch.Tensor, logits_s: torch.Tensor) -> None:
    if not (isinstance(logits_p, torch.Tensor) and isinstance(logits_s, torch.Tensor) and logits_p.ndim == 2
            and logits_p.shape == logits_s.shape):
        shapes = [tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__ for t in (logits_p, logits_s)]
        raise ValueError(f"logits_p and logits_s must be tensors of the same shape (B, P), got {shapes}")


def _check_actions(actions: torch.Tensor, b: int, pixels: int) -> None:
    if not (isinstance(actions, torch.Tensor) and actions.shape == (b, 2) and not actions.is_floating_point()
            and not actions.is_complex()):
        got = f"{actions.dtype} {tuple(actions.shape)}" if isinstance(actions, torch.Tensor) else type(actions).__name__
        raise ValueError(f"actions must be an integer tensor of shape ({b}, 2), got {got}")
    if b and (int(actions.min()) < 0 or int(actions.max()) >= pixels):
        raise ValueError(f"actions must be pixel indices in [0, {pixels}), got values in "
                         f"[{int(actions.min())}, {int(actions.max())}]")


def mask_outside(logits: torch.Tensor, obs: torch.Tensor, wholly_inside: bool = False) -> torch.Tensor:
    """``logits`` (B, P) with the pixels an action should not use set to ``MASKED_LOGIT``, read from the
    observation's outside fraction (channel ``OUTSIDE_CHANNEL`` of ``obs``, (B, C, rows, cols)).

    By default these are the pixels at least ``HALF_OUTSIDE`` outside the site. The env fails an action whose
    pixel centre lies outside, and such a pixel is at least half outside: the site is a rectangle (convex), so
    a line through the centre has the site on one side, and the pixel's samples are symmetric about the centre.
    So every action that fails this way is masked; a pixel at a corner of the site can be masked with its centre
    inside. With ``wholly_inside``, every pixel with any sample outside is masked. A row left with no pixel
    stays unmasked."""
    allowed = allowed_pixels(obs[:, OUTSIDE_CHANNEL], wholly_inside)
    if allowed.shape != logits.shape:
        raise ValueError(f"obs must hold one pixel per logit: {tuple(allowed.shape)} pixels for logits of shape "
                         f"{tuple(logits.shape)}")
    return logits.masked_fill(~allowed, MASKED_LOGIT)


def allowed_pixels(outside: torch.Tensor, wholly_inside: bool = False) -> torch.Tensor:
    """The pixels ``mask_outside`` leaves to an action, (B, P) bool, from the outside fraction (B, rows, cols)."""
    outside = outside.flatten(1)
    allowed = outside == 0 if wholly_inside else outside < HALF_OUTSIDE
    return allowed | ~allowed.any(1, keepdim=True)


def sample(logits_p: torch.Tensor, logits_s: torch.Tensor, rngs: Sequence[np.random.Generator]) -> torch.Tensor:
    """Draw (p, s) from the two heads, independently: (B, 2) int64, row r by Gumbel-max from ``rngs[r]`` (the
    same generator may serve several rows), so that a row's draw depends on its own logits and generator only,
    not on the rows beside it."""
    _check_logits(logits_p, logits_s)
    if len(rngs) != len(logits_p):
        raise ValueError(f"rngs must hold one generator per row ({len(logits_p)}), got {len(rngs)}")
    logits = torch.stack([logits_p.detach(), logits_s.detach()], 1).double().numpy()  # (B, 2, P)
    draws = np.array([rng.gumbel(size=logits.shape[1:]) for rng in rngs]).reshape(logits.shape)
    return torch.from_numpy((logits + draws).argmax(-1).astype(np.int64))


def mode(logits_p: torch.Tensor, logits_s: torch.Tensor) -> torch.Tensor:
    """The most likely (p, s): the argmax of each head, (B, 2) int64 (ties go to the lowest pixel index)."""
    _check_logits(logits_p, logits_s)
    return torch.stack([logits_p.argmax(-1), logits_s.argmax(-1)], 1)


def _entropy(logp_p: torch.Tensor, logp_s: torch.Tensor) -> torch.Tensor:
    # 0 * MASKED_LOGIT is 0: the masked pixels add nothing (with -inf logits this would be NaN)
    return -(logp_p.exp() * logp_p).sum(-1) - (logp_s.exp() * logp_s).sum(-1)


def log_prob_entropy(logits_p: torch.Tensor, logits_s: torch.Tensor,
                     actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log pi(p) + log pi(s) of ``actions`` (B, 2) and H(p) + H(s), both (B,), from one log-softmax per head.

    The one computation of both for every learner (the PPO rollout and update, ``log_prob``, ``entropy``): on
    ``PolicyNet``'s logits a masked pixel holds ``MASKED_LOGIT``, its probability is exactly 0 in float32, so
    the log-softmax normalizes over the valid pixels only and the entropy sums over them only (MaskablePPO's
    masked categorical)."""
    _check_logits(logits_p, logits_s)
    _check_actions(actions, logits_p.shape[0], logits_p.shape[1])
    a = actions.long()
    logp_p, logp_s = torch.log_softmax(logits_p, -1), torch.log_softmax(logits_s, -1)
    logp = logp_p.gather(1, a[:, :1]).squeeze(1) + logp_s.gather(1, a[:, 1:]).squeeze(1)
    return logp, _entropy(logp_p, logp_s)


def log_prob(logits_p: torch.Tensor, logits_s: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log pi(p) + log pi(s) of ``actions`` (B, 2): (B,) (``log_prob_entropy``)."""
    return log_prob_entropy(logits_p, logits_s, actions)[0]


def entropy(logits_p: torch.Tensor, logits_s: torch.Tensor) -> torch.Tensor:
    """H(p) + H(s), the joint action's entropy (the heads are independent): (B,), as ``log_prob_entropy``."""
    _check_logits(logits_p, logits_s)
    return _entropy(torch.log_softmax(logits_p, -1), torch.log_softmax(logits_s, -1))


__all__ = ["HALF_OUTSIDE", "HIDDEN", "LAMBDA_SIGMA_RANGE", "MASKED_LOGIT", "NETWORKS", "NORMS", "OUTSIDE_CHANNEL",
           "VARIANTS", "allowed_pixels", "BasicBlock", "Encoder", "GaussianPrior", "PolicyNet", "ValueNet",
           "check_lambda_sigma", "dozer_pixels", "entropy", "log_prob", "log_prob_entropy", "mask_outside", "mode",
           "parameter_count", "sample"]
