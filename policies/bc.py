"""Behaviour cloning (the paper's BC): fit ``PolicyNet``'s two heads to the expert's (p, s) by cross-entropy.

The paper writes its loss as a cross-entropy between pi_theta and the expert's action; with one-hot targets
that is the negative log-likelihood of the expert's p plus that of its s (``bc_loss``, which the RL+BC hybrid
reuses). Training is seeded throughout (``torch.manual_seed`` for the weights, a numpy ``Generator`` for the
split and the shuffling). The held-out episodes are whole episodes, not steps: the steps of one episode are
near-duplicates of each other, and a split by step would measure memory rather than generalization.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from agpnet_taichi.env.dataset import Dataset, load_dataset
from agpnet_taichi.progress import ProgressBar

from .networks import VARIANTS, PolicyNet, check_lambda_sigma, mode


@dataclass(frozen=True)
class BCConfig:
    """Hyper-parameters of ``train_bc``; every field validated on construction."""

    lr: float = 1e-3
    """AdamW's learning rate, > 0."""
    epochs: int = 30
    """Passes over the training episodes' steps, >= 1."""
    batch_size: int = 64
    """Steps per gradient step, >= 1 (the last batch of an epoch may be smaller)."""
    weight_decay: float = 1e-4
    """AdamW's decoupled weight decay, >= 0."""
    seed: int = 0
    """Seeds the initial weights (when ``train_bc`` builds the net), the split and the shuffling; [0, 2^63)."""
    holdout: float = 0.2
    """Share of the episodes held out to measure agreement, in [0, 1): rounded to whole episodes, at least
    one when > 0, and at least one episode is left to train on. 0 trains on everything."""
    variant: str = "yolo"
    """Encoder of the net ``train_bc`` builds when none is given (the paper's best policy is YOLO-lite)."""
    lambda_sigma: float = 3.0
    """Sigma factor of that net's Gaussian prior, in [1, 4] (the paper's best is 3)."""

    def __post_init__(self) -> None:
        def number(v) -> bool:
            return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)

        def integer(v) -> bool:
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

        if not (number(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a finite number > 0, got {self.lr!r}")
        if not (integer(self.epochs) and 1 <= self.epochs <= 100_000):
            raise ValueError(f"epochs must be an integer in [1, 100000], got {self.epochs!r}")
        if not (integer(self.batch_size) and 1 <= self.batch_size <= 1 << 20):
            raise ValueError(f"batch_size must be an integer in [1, 2^20], got {self.batch_size!r}")
        if not (number(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0, got {self.weight_decay!r}")
        if not (integer(self.seed) and 0 <= self.seed < 2**63):
            raise ValueError(f"seed must be an integer in [0, 2^63), got {self.seed!r}")
        if not (number(self.holdout) and 0 <= self.holdout < 1):
            raise ValueError(f"holdout must be a number in [0, 1), got {self.holdout!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        check_lambda_sigma(self.lambda_sigma)


def bc_loss(logits_p: torch.Tensor, logits_s: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """The BC loss: mean cross-entropy of the expert's p under the p head plus that of its s under the s head
    (a scalar). ``logits_*`` are (B, P), prior and outside mask included (what ``PolicyNet`` returns), so the
    softmax is over the valid pixels only, as in the rollout and the PPO update, and a masked pixel's raw logit
    changes neither the loss nor its gradient; ``actions`` (B, 2)."""
    if not (isinstance(logits_p, torch.Tensor) and isinstance(logits_s, torch.Tensor) and logits_p.ndim == 2
            and logits_p.shape == logits_s.shape):
        raise ValueError("logits_p and logits_s must be tensors of the same shape (B, P)")
    b, pixels = logits_p.shape
    if not (isinstance(actions, torch.Tensor) and actions.shape == (b, 2) and not actions.is_floating_point()):
        got = f"{actions.dtype} {tuple(actions.shape)}" if isinstance(actions, torch.Tensor) else type(actions).__name__
        raise ValueError(f"actions must be an integer tensor of shape ({b}, 2), got {got}")
    a = actions.long()
    return F.cross_entropy(logits_p, a[:, 0]) + F.cross_entropy(logits_s, a[:, 1])


def action_agreement(predicted: np.ndarray, expert: np.ndarray, grid: tuple[int, int]) -> dict[str, float]:
    """How often ``predicted`` (N, 2) names the ``expert``'s (N, 2) pixels: exactly (``p_exact``,
    ``s_exact``), and within one pixel (``p_within1``, ``s_within1``: the 3 x 3 block around it, Chebyshev
    distance <= 1). Chance is 1 / P for exact and at most 9 / P within one pixel."""
    predicted, expert = np.asarray(predicted), np.asarray(expert)
    if predicted.shape != expert.shape or predicted.ndim != 2 or predicted.shape[1] != 2:
        raise ValueError(f"predicted and expert must both have shape (N, 2), got {predicted.shape} and {expert.shape}")
    cols = grid[1]
    out = {}
    for k, name in enumerate(("p", "s")):
        a, b = predicted[:, k], expert[:, k]
        near = np.maximum(np.abs(a // cols - b // cols), np.abs(a % cols - b % cols)) <= 1
        out[f"{name}_exact"] = float(np.mean(a == b)) if len(a) else float("nan")
        out[f"{name}_within1"] = float(np.mean(near)) if len(a) else float("nan")
    return out


def split_episodes(episodes: int, holdout: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) episode indices, each sorted: round(holdout * E) episodes drawn by ``rng``, at least one
    when holdout > 0, leaving at least one to train on."""
    if holdout <= 0:
        return np.arange(episodes), np.arange(0)
    if episodes < 2:
        raise ValueError(f"holdout > 0 needs at least 2 episodes in the dataset, got {episodes}")
    n = min(max(1, int(round(holdout * episodes))), episodes - 1)
    order = rng.permutation(episodes)
    return np.sort(order[n:]), np.sort(order[:n])


def predict_holdout(net: PolicyNet, obs: torch.Tensor, actions: torch.Tensor, batch: int) -> tuple[float, np.ndarray]:
    """The mean BC loss and the argmax actions over ``obs``, in eval mode and in batches."""
    net.eval()
    losses, chosen = [], []
    with torch.no_grad():
        for i in range(0, len(obs), batch):
            lp, ls = net(obs[i:i + batch])
            losses.append(float(bc_loss(lp, ls, actions[i:i + batch])) * len(lp))
            chosen.append(mode(lp, ls).numpy())
    return sum(losses) / len(obs), np.concatenate(chosen)


class BCLoop:
    """BC's gradient steps, the one loop both ``train_bc`` and ``agpnet train`` run: shuffled batches of
    ``train_rows``, a new permutation by ``rng`` each time they run out (an epoch; its last batch may be smaller).
    ``extra_loss(step, obs)`` may add a loss to a step (the CURL loss of bc+cl: ``(loss, metrics)`` or None);
    ``after_step()`` then runs after the optimizer's step (CURL's key update). ``state()`` and ``load`` resume
    it exactly."""

    def __init__(self, net: PolicyNet, obs: torch.Tensor, actions: torch.Tensor, train_rows: np.ndarray,
                 rng: np.random.Generator, optimizer: torch.optim.Optimizer, batch_size: int,
                 extra_loss=None, after_step=None):
        self.net, self.obs, self.actions, self.train_rows = net, obs, actions, train_rows
        self.rng, self.optimizer, self.batch_size = rng, optimizer, batch_size
        self.extra_loss, self.after_step = extra_loss, after_step
        self.order, self.pos, self.step = train_rows[rng.permutation(len(train_rows))], 0, 0

    def state(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "rng": self.rng.bit_generator.state,
                "order": self.order.copy(), "pos": self.pos}

    def load(self, state: dict, step: int) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.rng.bit_generator.state = state["rng"]
        self.order, self.pos, self.step = np.asarray(state["order"]), int(state["pos"]), int(step)

    def run_step(self) -> tuple[dict, int]:
        """One gradient step; returns its metrics (``losses/bc_loss`` and the extra loss's) and its rows."""
        self.net.train()
        if self.pos >= len(self.order):
            self.order, self.pos = self.train_rows[self.rng.permutation(len(self.train_rows))], 0
        rows = torch.from_numpy(self.order[self.pos:self.pos + self.batch_size])
        self.pos += self.batch_size
        lp, ls = self.net(self.obs[rows])
        loss = bc_loss(lp, ls, self.actions[rows])
        metrics = {"losses/bc_loss": float(loss.detach())}
        extra = self.extra_loss(self.step, self.obs[rows]) if self.extra_loss is not None else None
        if extra is not None:
            loss = loss + extra[0]
            metrics.update(extra[1])
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if extra is not None and self.after_step is not None:
            self.after_step()
        self.step += 1
        return metrics, len(rows)


def train_bc(dataset, config: BCConfig | None = None, net: PolicyNet | None = None,
             progress: bool = False) -> tuple[PolicyNet, dict]:
    """Clone the expert of ``dataset`` (a ``dataset.Dataset``, or the path of one for ``load_dataset``) into
    ``net`` (default: a new ``PolicyNet.for_config`` of the dataset's config, ``config.variant`` and
    ``config.lambda_sigma``, seeded by ``config.seed``). Returns the net, in eval mode, and the history:
    ``train_episodes`` and ``holdout_episodes`` (indices into the episode table), ``chance`` (1 / P) and
    ``epochs``, one dict per epoch with ``train_loss`` and, with held-out episodes, ``holdout_loss`` and the
    agreement of the argmax actions with the expert's (``action_agreement``)."""
    config = BCConfig() if config is None else config
    if not isinstance(config, BCConfig):
        raise ValueError(f"config must be a BCConfig or None, got {type(config).__name__}")
    if isinstance(dataset, (str, os.PathLike)):
        dataset = load_dataset(dataset)
    if not isinstance(dataset, Dataset):
        raise ValueError(f"dataset must be a Dataset (agpnet_taichi.env.dataset.load_dataset) or the path of one, got "
                         f"{type(dataset).__name__}")
    env_config = dataset.env_config()
    obs_cfg = env_config.observation
    if net is not None and not (isinstance(net, PolicyNet) and net.obs_shape == obs_cfg.shape
                                and net.pixels == obs_cfg.pixels):
        raise ValueError(f"net must be a PolicyNet for observations of shape {obs_cfg.shape} and "
                         f"{obs_cfg.pixels} pixels (the dataset's), got "
                         f"{getattr(net, 'obs_shape', type(net).__name__)}")
    rng = np.random.default_rng(config.seed)
    train_eps, hold_eps = split_episodes(dataset.episodes(), config.holdout, rng)

    torch.manual_seed(config.seed)
    if net is None:
        net = PolicyNet.for_config(env_config, config.variant, config.lambda_sigma)
    obs = torch.from_numpy(np.ascontiguousarray(dataset.observations))
    actions = torch.from_numpy(np.ascontiguousarray(dataset.actions))
    train_rows = np.flatnonzero(np.isin(dataset.episode, train_eps))
    hold_rows = np.flatnonzero(np.isin(dataset.episode, hold_eps))
    hold_obs, hold_act = obs[hold_rows], actions[hold_rows]
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    loop = BCLoop(net, obs, actions, train_rows, rng, opt, config.batch_size)
    steps_per_epoch = -(-len(train_rows) // config.batch_size)

    history = {"train_episodes": train_eps.tolist(), "holdout_episodes": hold_eps.tolist(),
               "train_steps": len(train_rows), "holdout_steps": len(hold_rows), "chance": 1.0 / obs_cfg.pixels,
               "epochs": []}
    with ProgressBar(progress, "bc epochs", config.epochs) as advance:
        for epoch in range(config.epochs):
            total = 0.0
            for _ in range(steps_per_epoch):
                metrics, rows = loop.run_step()
                total += metrics["losses/bc_loss"] * rows
            record = {"epoch": epoch + 1, "train_loss": total / len(train_rows)}
            if len(hold_rows):
                record["holdout_loss"], chosen = predict_holdout(net, hold_obs, hold_act, max(config.batch_size, 256))
                record.update(action_agreement(chosen, hold_act.numpy(), obs_cfg.pixel_grid))
            history["epochs"].append(record)
            advance()
    net.eval()
    return net, history


__all__ = ["BCConfig", "BCLoop", "action_agreement", "bc_loss", "split_episodes", "train_bc"]
