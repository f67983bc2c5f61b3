"""CURL (Laskin, Srinivas and Abbeel 2020), the paper's RL+CL: a contrastive loss on the policy's encoder.

Two augmented views of the same observation must match each other better than any other observation of the
batch. The query view goes through the policy's own encoder (shared: the loss trains its embedding layer, the
paper's setting, or with ``scope="encoder"`` all of it), the key view through a momentum copy of the whole
encoder (no gradient, an exponential moving average of the query's weights, so that the targets change
slowly). A projection maps both to ``feature_dim`` units and a learned bilinear similarity scores every pair,
logits = q W k^T; InfoNCE is the cross-entropy with the diagonal (the same observation) as the positive of
each row.

The augmentation (``HeightMapAugment``) fits height maps: a random translation of the observation padded with
the "outside" marking, and optionally a small offset of the heights. The paper skipped cropping (its agent
already sees a crop of the site); ``pad=0`` gives that setting. ``agpnet train`` adds it as ``+cl``
(``policies.train``).
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.func import functional_call
from torch.nn import functional as F

from ..checks import is_int, is_number

MAX_PAD = 64
"""Most pixels a view may shift (each way)."""
SCOPES = ("embedding", "encoder")
"""What of the encoder the CURL loss trains: ``encoder.embed`` only (the paper's), or the whole encoder."""


def _check_obs(obs, min_batch: int = 1) -> None:
    if not (isinstance(obs, torch.Tensor) and obs.ndim == 4 and obs.dtype == torch.float32
            and obs.shape[0] >= min_batch and obs.shape[1] >= 2):
        got = f"{obs.dtype} {tuple(obs.shape)}" if isinstance(obs, torch.Tensor) else type(obs).__name__
        raise ValueError(f"obs must be a float32 tensor (B, C, rows, cols) with B >= {min_batch} and C >= 2 "
                         f"(channel 0 dH, channel 1 the outside share), got {got}")


class HeightMapAugment:
    """Random translations of height-map observations (B, C, rows, cols), seeded.

    Each observation is padded by ``pad`` pixels on every side with what the env shows outside the site
    (channel 0 = 0, channel 1 = 1, further channels 0) and a (rows, cols) window is cut at a random offset in
    [0, 2 pad] per observation: the view shifts by up to ``pad`` pixels each way and what comes in is marked
    outside. The view is ego-centric (the dozer faces up at a fixed place), so a small shift keeps the
    geometry (pile shapes, slopes, the heading); a flip or a rotation would turn ahead into behind or left
    into right and change what an action means, so there are none.

    ``height_noise`` > 0 adds to channel 0 one offset per observation, normal with that standard deviation
    (in channel-0 units, dH / dh_range), only on pixels wholly inside the site (channel 1 == 0), clipped to
    the observation's range [-1, 1]: the soil's shape matters, not its level to a few centimetres.

    ``seed`` seeds the augmentation's own ``torch.Generator`` (``self.generator``): the same seed and the same
    calls give the same views, and the global torch RNG is left alone."""

    def __init__(self, pad: int = 2, height_noise: float = 0.0, seed: int = 0):
        if not (is_int(pad) and 0 <= pad <= MAX_PAD):
            raise ValueError(f"pad must be an integer in [0, {MAX_PAD}] (pixels), got {pad!r}")
        if not (is_number(height_noise) and 0.0 <= height_noise <= 1.0):
            raise ValueError(f"height_noise must be a number in [0, 1] (channel-0 units), got {height_noise!r}")
        if not (is_int(seed) and 0 <= seed < 2**63):
            raise ValueError(f"seed must be an integer in [0, 2**63), got {seed!r}")
        self.pad, self.height_noise = int(pad), float(height_noise)
        self.generator = torch.Generator().manual_seed(int(seed))

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        _check_obs(obs)
        b, c, rows, cols = obs.shape
        out = obs
        if self.pad:
            p = self.pad
            fill = torch.zeros(c, dtype=obs.dtype, device=obs.device)
            fill[1] = 1.0
            padded = fill.view(1, c, 1, 1).expand(b, c, rows + 2 * p, cols + 2 * p).clone()
            padded[:, :, p:p + rows, p:p + cols] = obs
            dy = torch.randint(0, 2 * p + 1, (b,), generator=self.generator).to(obs.device)
            dx = torch.randint(0, 2 * p + 1, (b,), generator=self.generator).to(obs.device)
            r = (dy[:, None] + torch.arange(rows, device=obs.device))[:, :, None]  # (B, rows, 1)
            k = (dx[:, None] + torch.arange(cols, device=obs.device))[:, None, :]  # (B, 1, cols)
            batch = torch.arange(b, device=obs.device)[:, None, None]
            out = padded.permute(0, 2, 3, 1)[batch, r, k].permute(0, 3, 1, 2).contiguous()  # (B, C, rows, cols)
        if self.height_noise:
            offset = torch.randn(b, generator=self.generator).to(obs.device, obs.dtype) * self.height_noise
            inside = out[:, 1] == 0
            out = out.clone() if out is obs else out
            out[:, 0] = torch.where(inside, (out[:, 0] + offset[:, None, None]).clamp(-1.0, 1.0), out[:, 0])
        return out if out is not obs else obs.clone()


class CURL(nn.Module):
    """The contrastive loss on ``encoder`` (the policy's, shared: ``loss`` back-propagates into it).

    ``encoder`` maps (B, C, rows, cols) to (B, ``encoder.features``) (``networks.Encoder``). ``scope`` is what
    of it the loss trains: ``"embedding"`` (the paper's: "the embedding layer") back-propagates through the
    conv stack's activations into ``encoder.embed`` only, the stack's parameters taking part in the query pass
    as constants (no gradient from this loss; the policy's own losses still train them); ``"encoder"`` trains
    the whole encoder. Either way the key encoder copies the whole encoder. The key encoder and the key
    projection are momentum copies (``update_key``: key <- m key + (1 - m) query, parameters;
    buffers such as batch-norm statistics are copied); they never get a gradient. ``momentum`` in [0, 1):
    0.95 follows CURL's 0.05 update rate for the encoder. The projection is a linear layer and a LayerNorm to
    ``feature_dim`` units; ``W`` is the bilinear similarity (CURL's), learned.

    ``parameters()`` holds the shared encoder; an optimizer that already holds the policy should add only
    ``own_parameters()`` (the projection and W). ``scope="embedding"`` needs an encoder with ``embed`` and
    ``stack`` modules whose forward is ``stack(embed(obs)).flatten(1)``, as ``networks.Encoder``."""

    def __init__(self, encoder: nn.Module, feature_dim: int = 50, momentum: float = 0.95,
                 augment: HeightMapAugment | None = None, scope: str = "embedding"):
        super().__init__()
        features = getattr(encoder, "features", None)
        if not (isinstance(encoder, nn.Module) and is_int(features) and features >= 1):
            raise ValueError(f"encoder must be an nn.Module with an integer .features >= 1 (networks.Encoder), "
                             f"got {type(encoder).__name__}")
        if not (is_int(feature_dim) and 1 <= feature_dim <= 65536):
            raise ValueError(f"feature_dim must be an integer in [1, 65536], got {feature_dim!r}")
        if not (is_number(momentum) and 0.0 <= momentum < 1.0):
            raise ValueError(f"momentum must be a number in [0, 1), got {momentum!r}")
        if augment is not None and not isinstance(augment, HeightMapAugment):
            raise ValueError(f"augment must be a HeightMapAugment or None, got {type(augment).__name__}")
        if not (isinstance(scope, str) and scope in SCOPES):
            raise ValueError(f"scope must be one of {SCOPES}, got {scope!r}")
        if scope == "embedding" and not all(isinstance(getattr(encoder, name, None), nn.Module)
                                            for name in ("embed", "stack")):
            raise ValueError(f"scope 'embedding' needs an encoder with .embed and .stack modules (networks.Encoder), "
                             f"got {type(encoder).__name__}; use scope 'encoder'")
        self.feature_dim, self.momentum, self.scope = int(feature_dim), float(momentum), scope
        self.augment = HeightMapAugment() if augment is None else augment
        self.encoder = encoder
        self.projection = nn.Sequential(nn.Linear(int(features), self.feature_dim), nn.LayerNorm(self.feature_dim))
        self.key_encoder = copy.deepcopy(encoder).requires_grad_(False)
        self.key_projection = copy.deepcopy(self.projection).requires_grad_(False)
        self.W = nn.Parameter(torch.empty(self.feature_dim, self.feature_dim))
        nn.init.orthogonal_(self.W)

    def own_parameters(self) -> list[nn.Parameter]:
        """The parameters CURL adds to the policy's: the projection and W."""
        return [*self.projection.parameters(), self.W]

    def pairs(self) -> list[tuple[nn.Module, nn.Module]]:
        return [(self.key_encoder, self.encoder), (self.key_projection, self.projection)]

    @torch.no_grad()
    def update_key(self) -> None:
        """key <- m key + (1 - m) query for every parameter; buffers copied."""
        m = self.momentum
        for key, query in self.pairs():
            for k, q in zip(key.parameters(), query.parameters()):
                k.copy_(m * k + (1 - m) * q)
            for k, q in zip(key.buffers(), query.buffers()):
                k.copy_(q)

    def query_features(self, anchor: torch.Tensor) -> torch.Tensor:
        """(B, features): the encoder on ``anchor``; with scope "embedding" the stack's parameters enter detached,
        so the gradient passes through the stack's activations into ``encoder.embed`` alone."""
        if self.scope == "encoder":
            return self.encoder(anchor)
        stack = self.encoder.stack
        frozen = {name: p.detach() for name, p in stack.named_parameters()}  # buffers: the module's own (BN stats)
        return functional_call(stack, frozen, (self.encoder.embed(anchor),)).flatten(1)

    def logits(self, anchor: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
        """(B, B) scores q_i W k_j^T, each row less its maximum (the softmax is the same, exp cannot overflow)."""
        q = self.projection(self.query_features(anchor))
        with torch.no_grad():
            self.key_encoder.train(self.training)
            self.key_projection.train(self.training)
            k = self.key_projection(self.key_encoder(positive))
        scores = q @ self.W @ k.T
        return scores - scores.max(dim=1, keepdim=True).values

    def loss(self, obs: torch.Tensor) -> torch.Tensor:
        """InfoNCE on two augmented views of each observation of ``obs`` (B >= 2): a scalar tensor whose
        gradient reaches the projection, W and the encoder (scope "embedding": its ``embed`` only)."""
        _check_obs(obs, min_batch=2)
        anchor, positive = self.augment(obs), self.augment(obs)
        logits = self.logits(anchor, positive)
        return F.cross_entropy(logits, torch.arange(len(obs), device=obs.device))


__all__ = ["CURL", "SCOPES", "HeightMapAugment"]
