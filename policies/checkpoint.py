"""Network checkpoints, and ``NetworkPolicy``: a trained ``PolicyNet`` behind the policies' ``act`` interface.

A checkpoint is one ``torch.save`` file, written atomically, that ``torch.load(weights_only=True)`` reads back:
a dict of plain types (str, int, float, bool, None, lists, dicts) and the state dict's tensors, so loading
one runs no pickled code. It holds the network's class and constructor arguments (the net is rebuilt, then its
weights loaded), the ``EnvConfig`` it was made for (``io.config_dict``), and a SHA-256 of the state dict,
since a zip member of torch's format can be damaged without torch noticing. The layout is in
``docs/training.md``.
"""

from __future__ import annotations

import datetime
import hashlib
import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from agpnet_taichi import __version__
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.io import atomic_write, check_format, config_difference, config_dict, jsonable

from .networks import NETWORKS, PolicyNet, mask_outside, mode, sample

FORMAT = "agpnet-checkpoint"
FORMAT_VERSION = 1
"""Bumped on any change to the keys below or their meaning; the reader refuses versions it does not know."""
KEYS = {"format": str, "format_version": int, "network": str, "kwargs": dict, "config": dict, "state_dict": dict,
        "sha256": str, "agpnet_version": str, "torch_version": str, "created": str, "user": dict}
"""The top-level entries of a checkpoint and their types."""


def state_digest(state_dict) -> str:
    """The hex SHA-256 of a state dict: every entry's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _tuples(value):
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def save_checkpoint(path, net: nn.Module, meta: dict | None = None, *, config) -> Path:
    """Write ``net`` (a ``PolicyNet`` or ``ValueNet``), made for environments built with ``config`` (an
    ``EnvConfig``), to ``path`` atomically; ``meta`` (JSON-like plain types: training settings, history) is
    stored under ``"user"``. Returns the path."""
    if not isinstance(path, (str, os.PathLike)) or Path(path).is_dir():
        raise ValueError(f"path must be a file path (str or os.PathLike, not a folder), got {path!r}")
    name = type(net).__name__
    if NETWORKS.get(name) is not type(net):
        raise ValueError(f"net must be one of {tuple(NETWORKS)}, got {name}")
    cfg = config_dict(config)
    if tuple(net.obs_shape) != config.observation.shape:
        raise ValueError(f"net reads observations of shape {tuple(net.obs_shape)}, but config's are "
                         f"{config.observation.shape}")
    if meta is not None and not isinstance(meta, dict):
        raise ValueError(f"meta must be a dict of plain types or None, got {type(meta).__name__}")
    user = jsonable(meta if meta is not None else {}, "meta")
    state = OrderedDict((k, v.detach().cpu().clone()) for k, v in net.state_dict().items())
    blob = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "network": name,
        "kwargs": net.constructor_args(),
        "config": cfg,
        "state_dict": state,
        "sha256": state_digest(state),
        "agpnet_version": __version__,
        "torch_version": str(torch.__version__),  # TorchVersion is not a plain str
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "user": user,
    }
    return atomic_write(path, lambda tmp: torch.save(blob, tmp))


def load_checkpoint(path, config=None) -> tuple[nn.Module, dict]:
    """Read the checkpoint at ``path`` and rebuild its network (in eval mode, on the CPU). With ``config`` (an
    ``EnvConfig``), refuse a network made for another config, naming the first field that differs. Returns
    the net and the header: every entry but ``state_dict`` (``meta["user"]`` is what ``save_checkpoint`` was
    given). Every problem is a ValueError naming the file."""
    if config is not None and not isinstance(config, EnvConfig):
        raise ValueError(f"config must be an EnvConfig or None, got {type(config).__name__}")
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a file path (str or os.PathLike), got {path!r}")
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such checkpoint file")

    def bad(what: str) -> ValueError:
        return ValueError(f"{path}: {what}")

    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises RuntimeError, EOFError, pickle errors... on a damaged file
        lines = [line.strip() for line in str(err).splitlines() if line.strip()] or [""]
        reason = next((line for line in lines if "WeightsUnpickler error" in line), lines[0])
        raise bad(f"not a readable checkpoint (truncated or corrupted?): {type(err).__name__}: {reason}") from err
    if not isinstance(blob, dict):
        raise bad(f"not an {FORMAT} file: a {type(blob).__name__}, not a dict")
    check_format(blob, FORMAT, FORMAT_VERSION, bad)
    for key, kind in KEYS.items():
        if not isinstance(blob.get(key), kind):
            raise bad(f"entry {key!r} must be a {kind.__name__}, got {type(blob.get(key)).__name__}")
    state = blob["state_dict"]
    if not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise bad("state_dict must hold only tensors")
    if state_digest(state) != blob["sha256"]:
        raise bad("the weights do not match their SHA-256 digest: the file is corrupted")
    cls = NETWORKS.get(blob["network"])
    if cls is None:
        raise bad(f"network must be one of {tuple(NETWORKS)}, got {blob['network']!r}")
    if config is not None:
        diff = config_difference(blob["config"], config_dict(config))
        if diff:
            raise bad(f"the network was made for another config: {diff}")
    try:
        net = cls(**{k: _tuples(v) for k, v in blob["kwargs"].items()})
    except (TypeError, ValueError) as err:
        raise bad(f"the stored arguments of {blob['network']} are refused: {err}") from err
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise bad(f"the weights do not fit {blob['network']}({blob['kwargs']}): {str(err).splitlines()[0]}") from err
    net.eval()
    return net, {k: v for k, v in blob.items() if k != "state_dict"}


class NetworkPolicy:
    """A ``PolicyNet`` as a policy: ``act(obs)`` takes (B, C, rows, cols) observations (numpy or torch) and
    returns (B, 2) int64 (p, s). By default the argmax of each head, deterministic; with ``sample=True`` the
    actions are drawn from the heads (Gumbel-max over the softmax), row r from ``rngs[r]`` where ``act`` is
    given one numpy generator per row (``rollout.run_episodes`` gives each episode its own:
    ``episode_rngs``), else from the policy's generator seeded with ``seed``; either way the draws repeat.

    The net runs row by row: oneDNN picks its convolution kernels by batch size, so a row's logits in a batch
    of 16 differ from its logits alone in the last bits, and an argmax could follow. Row by row, an episode's
    actions do not depend on the batch it ran in (``run_episodes``' slots, the shards of ``distributed``).

    ``inside_only`` (default True) keeps p and s on pixels wholly inside the site (observation channel 1 == 0;
    ``mask_outside(..., wholly_inside=True)``): the env fails an action whose pixel centre lies outside, and a
    pixel with no sample outside cannot have its centre there. Where a row has no such pixel the heads choose
    unmasked. This stricter mask acts at ``act`` only, on top of the net's own (``PolicyNet.outside_mask``:
    the pixels at least half outside), which training sees. SnP picks a pixel partly outside in 0.3 % of its
    actions, so the mask rarely binds on expert-like choices."""

    def __init__(self, net: PolicyNet, name: str, sample: bool = False, seed: int = 0, inside_only: bool = True):
        if not isinstance(net, PolicyNet):
            raise ValueError(f"net must be a PolicyNet, got {type(net).__name__}")
        if not (isinstance(name, str) and name):
            raise ValueError(f"name must be a non-empty string, got {name!r}")
        if not isinstance(sample, bool):
            raise ValueError(f"sample must be a bool, got {sample!r}")
        if not isinstance(inside_only, bool):
            raise ValueError(f"inside_only must be a bool, got {inside_only!r}")
        if not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and 0 <= seed < 2**63):
            raise ValueError(f"seed must be an integer in [0, 2^63), got {seed!r}")
        self.net, self.name, self.sample, self.inside_only = net, name, sample, inside_only
        self.rng = np.random.default_rng(int(seed))

    @property
    def episode_rngs(self) -> bool:
        """Whether ``act`` draws (takes ``rngs``): ``sample``."""
        return self.sample

    @classmethod
    def from_checkpoint(cls, path, config=None, name: str | None = None, sample: bool = False,
                        seed: int = 0, inside_only: bool = True) -> NetworkPolicy:
        """The policy of the checkpoint at ``path`` (``load_checkpoint(path, config)``), named ``name`` or the
        file's stem."""
        net, meta = load_checkpoint(path, config)
        if not isinstance(net, PolicyNet):
            raise ValueError(f"{path}: holds a {meta['network']}, not a PolicyNet")
        return cls(net, name if name is not None else Path(path).stem, sample, seed, inside_only)

    def act(self, obs, rngs=None) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, np.float32) if not isinstance(obs, torch.Tensor) else obs,
                            dtype=torch.float32)
        was_training = self.net.training
        self.net.eval()
        try:
            with torch.no_grad():
                heads = [self.net(x[r:r + 1]) for r in range(len(x))] or [self.net(x)]
        finally:
            self.net.train(was_training)
        lp, ls = (torch.cat(h) for h in zip(*heads))
        if self.inside_only:
            lp, ls = mask_outside(lp, x, wholly_inside=True), mask_outside(ls, x, wholly_inside=True)
        actions = sample(lp, ls, [self.rng] * len(x) if rngs is None else rngs) if self.sample else mode(lp, ls)
        return actions.numpy().astype(np.int64)


__all__ = ["FORMAT", "FORMAT_VERSION", "NetworkPolicy", "load_checkpoint", "save_checkpoint", "state_digest"]
