"""PPO for the grading MDP (the paper's RL learner), after CleanRL's ``ppo.py``, with the losses as pure functions.

The policy has two Categorical heads over the view's P pixels, p (where the push ends) and s (where the next
starts): ``policy_net(obs) -> (logits_p, logits_s)``, each (B, P), the Gaussian prior already added, and
``value_net(obs) -> (B,)``. An action's log-probability is the sum of its heads' (they are independent given
the observation), and so is the entropy (``networks.log_prob_entropy``, for the rollout and the update alike).
Invalid-action masking lives in the logits (``PolicyNet``'s ``outside_mask``: a masked pixel's logit is
``MASKED_LOGIT``): the rollout samples from them, and the log-probs and entropy it stores and the update
recomputes are over the valid pixels only, as sb3-contrib's MaskablePPO does.

- ``gae``: generalized advantage estimation over a (T, B) rollout, with the vector env's two kinds of ends:
  bootstrap from the final observation's value at truncation, not at termination; nothing crosses either.
- ``ppo_losses``: the clipped surrogate, the clipped value loss, the entropy bonus and the diagnostics.
- ``train_ppo``: rollouts on one ``GradingVectorEnv`` (SAME_STEP autoreset), GAE, minibatch epochs with Adam,
  optionally plus the behaviour-cloning loss (the paper's RL+BC: L = L_PPO + l_b L_BC).

See docs/training.md for the algorithm as implemented, the settings, the metrics and the measured speed.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from ..checks import is_int, is_number
from ..env import EnvConfig, GradingVectorEnv
from ..env.scenarios import scenario_names
from ..kernels import STORAGES
from ..progress import ProgressBar
from ..sim.soil_sim import ARCHS, BACKENDS
from .networks import log_prob_entropy  # one masked categorical for the rollout, the update and the nets


@dataclass(frozen=True)
class PPOConfig:
    """Every setting of a PPO run; validated on construction. Defaults follow CleanRL's ``ppo.py`` where the
    grading MDP does not ask otherwise (episodes of tens of actions, expensive steps)."""

    num_envs: int = 8
    """B: sites stepped together on one vector env, in [1, 4096]."""
    num_steps: int = 64
    """T: steps per env in each rollout, >= 1; a batch holds num_envs * num_steps transitions."""
    total_steps: int = 100_000
    """Env steps (actions, over all envs) to train for; the run makes total_steps // batch_size updates, so it
    must be at least one batch."""
    lr: float = 2.5e-4
    """Adam's learning rate (at the start, with ``anneal_lr``), > 0."""
    anneal_lr: bool = True
    """Decay the learning rate linearly from ``lr`` towards 0 over the updates (CleanRL's schedule)."""
    gamma: float = 0.99
    """Discount factor, in [0, 1]."""
    gae_lambda: float = 0.95
    """GAE's lambda, in [0, 1]: 0 is the one-step TD error, 1 the Monte Carlo return less the value."""
    num_minibatches: int = 4
    """Minibatches per epoch, >= 1; must divide the batch, so that every transition is used once an epoch."""
    update_epochs: int = 4
    """Passes over each batch, >= 1."""
    norm_adv: bool = True
    """Normalize the advantages per minibatch (zero mean, unit standard deviation); needs minibatches of at
    least 2 transitions."""
    clip_coef: float = 0.2
    """The surrogate's clipping range epsilon (the ratio is clipped to [1 - eps, 1 + eps]), > 0; also the
    value clipping range with ``clip_vloss``."""
    clip_vloss: bool = True
    """Clip the value update to +- clip_coef around the rollout's values (as CleanRL and PPO2)."""
    ent_coef: float = 0.01
    """Weight of the entropy bonus, >= 0."""
    vf_coef: float = 0.5
    """Weight of the value loss, >= 0."""
    max_grad_norm: float = 0.5
    """Clip the global gradient norm (policy and value together) to this, > 0."""
    target_kl: float | None = None
    """Stop an update's epochs early once an epoch's mean approx_kl exceeds this (> 0); None never stops."""
    seed: int = 0
    """Seeds torch (``torch.manual_seed``), the sampling generator and the env (``reset(seed=seed)``: env i
    gets seed + i); an integer >= 0."""
    bc_coef: float = 0.0
    """l_b, the weight of the behaviour-cloning loss on the expert data (the paper's RL+BC); >= 0, 0 for plain
    PPO. The PPO loss keeps weight l_p = 1: only the ratio l_b / l_p matters, since Adam's steps hardly depend
    on the loss's scale."""
    scenario: str | tuple[str, ...] = "random"
    """The training scenario, one of ``scenarios.SCENARIOS``, or several: env i trains on the (i mod n)-th
    (``GradingCore``; e.g. ("init", "edge") with 8 envs: 4 each)."""
    backend: str = "taichi"
    """The simulator, one of ``sim.BACKENDS``: ``taichi`` (the env's default) or ``light`` (the paper's model,
    numpy; the tests train on it)."""
    storage: str = "ndarray"
    """The Taichi backend's height storage, one of ``kernels.STORAGES`` (``fields`` is faster on long runs)."""
    arch: str = "auto"
    """The Taichi backend's architecture, one of ``soil_sim.ARCHS``."""

    def __post_init__(self) -> None:
        for name, low, high in (("num_envs", 1, 4096), ("num_steps", 1, None), ("total_steps", 1, None),
                                ("num_minibatches", 1, None), ("update_epochs", 1, None), ("seed", 0, None)):
            value = getattr(self, name)
            if not (is_int(value) and value >= low and (high is None or value <= high)):
                accepted = f"[{low}, {high}]" if high is not None else f">= {low}"
                raise ValueError(f"{name} must be an integer {accepted}, got {value!r}")
        for name in ("lr", "clip_coef", "max_grad_norm"):
            value = getattr(self, name)
            if not (is_number(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("ent_coef", "vf_coef", "bc_coef"):
            value = getattr(self, name)
            if not (is_number(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        for name in ("gamma", "gae_lambda"):
            value = getattr(self, name)
            if not (is_number(value) and 0 <= value <= 1):
                raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
        for name in ("anneal_lr", "norm_adv", "clip_vloss"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        if self.target_kl is not None and not (is_number(self.target_kl) and self.target_kl > 0):
            raise ValueError(f"target_kl must be None or a finite number > 0, got {self.target_kl!r}")
        if len(scenario_names(self.scenario)) > self.num_envs:
            raise ValueError(f"scenario names at most num_envs ({self.num_envs}) scenarios, got {self.scenario!r}")
        for name, accepted in (("backend", BACKENDS), ("storage", STORAGES),
                               ("arch", ARCHS)):
            if getattr(self, name) not in accepted:
                raise ValueError(f"{name} must be one of {accepted}, got {getattr(self, name)!r}")
        if self.batch_size % self.num_minibatches:
            raise ValueError(f"num_minibatches must divide the batch (num_envs * num_steps = {self.batch_size}), "
                             f"got {self.num_minibatches}")
        if self.norm_adv and self.minibatch_size < 2:
            raise ValueError(f"num_minibatches must leave at least 2 transitions per minibatch with norm_adv "
                             f"(at most {self.batch_size // 2}), got {self.num_minibatches}")
        if self.total_steps < self.batch_size:
            raise ValueError(f"total_steps must be at least one batch (num_envs * num_steps = {self.batch_size}), "
                             f"got {self.total_steps}")

    @property
    def batch_size(self) -> int:
        """Transitions per rollout: num_envs * num_steps."""
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_iterations(self) -> int:
        """Updates in the run: total_steps // batch_size (the remainder is not run)."""
        return self.total_steps // self.batch_size


# ---- the pure parts -----------------------------------------------------------------------------------------
def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
        truncated: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalized advantage estimates and returns (both (T, B)) of a (T, B) rollout.

    ``next_values[t]`` is the value of the observation that followed step t: ``values[t + 1]`` inside an
    episode, the value of ``infos["final_obs"]`` where step t truncated (SAME_STEP autoreset has already
    replaced the observation with the next episode's first), anything where it terminated (unused), and the
    value of the last observation at t = T - 1. The TD error bootstraps from it unless step t terminated (there
    is no future after a terminal state, but there is one after a time limit); the advantage carries nothing
    back across an end of either kind, since the next step belongs to another episode."""
    if not (is_number(gamma) and 0 <= gamma <= 1):
        raise ValueError(f"gamma must be a number in [0, 1], got {gamma!r}")
    if not (is_number(lam) and 0 <= lam <= 1):
        raise ValueError(f"lam must be a number in [0, 1], got {lam!r}")
    shape = rewards.shape
    if rewards.dim() != 2 or any(x.shape != shape for x in (values, next_values, terminated, truncated)):
        raise ValueError(f"rewards, values, next_values, terminated and truncated must all have one shape (T, B), "
                         f"got {[tuple(x.shape) for x in (rewards, values, next_values, terminated, truncated)]}")
    terminated, truncated = terminated.bool(), truncated.bool()
    bootstrap = (~terminated).to(values.dtype)
    carry = (~(terminated | truncated)).to(values.dtype)
    deltas = rewards + gamma * bootstrap * next_values - values
    advantages = torch.zeros_like(values)
    last = torch.zeros_like(values[0])
    for t in reversed(range(shape[0])):
        last = deltas[t] + gamma * lam * carry[t] * last
        advantages[t] = last
    return advantages, advantages + values


def ppo_losses(new_logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, new_values: torch.Tensor,
               old_values: torch.Tensor, returns: torch.Tensor, entropy: torch.Tensor, clip_coef: float,
               vf_clip: float | None, ent_coef: float, vf_coef: float, norm_adv: bool = True) -> dict:
    """The PPO losses of one minibatch (all inputs (N,)), as a dict of scalar tensors.

    - ``policy_loss``: the clipped surrogate, mean of max(-A r, -A clip(r, 1 - eps, 1 + eps)) with
      r = exp(new_logp - old_logp) and A the advantages, normalized over the minibatch when ``norm_adv``.
    - ``value_loss``: 0.5 mean (V - R)^2, or with ``vf_clip`` (a range, None for none) the larger of that and
      (V_old + clip(V - V_old, -vf_clip, vf_clip) - R)^2, so the value moves little further than the policy.
    - ``entropy``: the mean entropy; ``loss`` = policy_loss - ent_coef entropy + vf_coef value_loss.
    - diagnostics (no gradient): ``approx_kl`` = mean((r - 1) - log r) (unbiased and >= 0, Schulman's k3),
      ``old_approx_kl`` = mean(-log r), ``clipfrac`` = the share of |r - 1| > eps.
    """
    n = new_logp.shape
    tensors = (new_logp, old_logp, advantages, new_values, old_values, returns, entropy)
    if len(n) != 1 or any(x.shape != n for x in tensors):
        raise ValueError(f"new_logp, old_logp, advantages, new_values, old_values, returns and entropy must all "
                         f"have one shape (N,), got {[tuple(x.shape) for x in tensors]}")
    if not (is_number(clip_coef) and clip_coef > 0):
        raise ValueError(f"clip_coef must be a finite number > 0, got {clip_coef!r}")
    if vf_clip is not None and not (is_number(vf_clip) and vf_clip > 0):
        raise ValueError(f"vf_clip must be None or a finite number > 0, got {vf_clip!r}")
    for name, value in (("ent_coef", ent_coef), ("vf_coef", vf_coef)):
        if not (is_number(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    if norm_adv and n[0] < 2:
        raise ValueError(f"norm_adv needs at least 2 advantages to normalize, got {n[0]}")

    logratio = new_logp - old_logp
    ratio = logratio.exp()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean()
        old_approx_kl = (-logratio).mean()
        clipfrac = ((ratio - 1).abs() > clip_coef).float().mean()

    if norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    policy_loss = torch.max(-advantages * ratio,
                            -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)).mean()

    unclipped = (new_values - returns) ** 2
    if vf_clip is None:
        value_loss = 0.5 * unclipped.mean()
    else:
        clipped = old_values + torch.clamp(new_values - old_values, -vf_clip, vf_clip)
        value_loss = 0.5 * torch.max(unclipped, (clipped - returns) ** 2).mean()

    entropy = entropy.mean()
    loss = policy_loss - ent_coef * entropy + vf_coef * value_loss
    return {"loss": loss, "policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
            "approx_kl": approx_kl, "old_approx_kl": old_approx_kl, "clipfrac": clipfrac}


def sample_actions(logits_p: torch.Tensor, logits_s: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """(B, 2) int64 actions drawn from the two heads with ``generator`` (a CPU generator: the draws do not
    depend on the device the networks run on)."""
    p = torch.multinomial(torch.softmax(logits_p.detach().cpu().double(), -1), 1, generator=generator)
    s = torch.multinomial(torch.softmax(logits_s.detach().cpu().double(), -1), 1, generator=generator)
    return torch.cat([p, s], 1).to(logits_p.device)


def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """1 - Var(R - V) / Var(R): 1 for a perfect value function, 0 for a constant one, NaN when Var(R) = 0."""
    var = returns.var().item()
    return math.nan if var == 0 else 1.0 - (returns - values).var().item() / var


class NetPolicy:
    """A trained ``policy_net`` as a policy of ``agpnet_taichi.policies`` (``act(obs)``, for
    ``rollout.run_episodes`` and the evaluation): the most probable pixel of each head, or a draw from the heads
    with a generator seeded by ``seed`` when ``deterministic`` is False. The net runs in eval mode (its mode is
    restored after each call), so that a batch-normed net acts on its running statistics."""

    def __init__(self, policy_net: nn.Module, name: str = "ppo", deterministic: bool = True, seed: int = 0):
        self.net, self.name, self.deterministic = policy_net, name, deterministic
        self.generator = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        device = next(self.net.parameters()).device
        training = self.net.training
        self.net.eval()
        try:
            logits_p, logits_s = self.net(torch.as_tensor(np.asarray(obs, np.float32), device=device))
        finally:
            self.net.train(training)
        if self.deterministic:
            actions = torch.stack([logits_p.argmax(-1), logits_s.argmax(-1)], 1)
        else:
            actions = sample_actions(logits_p, logits_s, self.generator)
        return actions.cpu().numpy().astype(np.int64)


# ---- training -----------------------------------------------------------------------------------------------
def _check_nets(policy_net, value_net, obs_shape: tuple, pixels: int) -> None:
    """Refuse nets that are not modules, that hold batch norms, or whose outputs have the wrong shapes (probed
    in eval mode, without gradients, so that nothing in them moves).

    PPO runs the nets in train mode throughout, where a batch norm's output depends on the rest of the batch:
    the rollout (B observations) and the update (a minibatch) would then give one action two log-probabilities,
    and the ratio would not start at 1. A group norm (``networks``' ``norm="group"``) has no such dependence."""
    for name, net in (("policy_net", policy_net), ("value_net", value_net)):
        if not isinstance(net, nn.Module) or not any(True for _ in net.parameters()):
            raise ValueError(f"{name} must be a torch.nn.Module with parameters, got {type(net).__name__}")
        if any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in net.modules()):
            raise ValueError(f"{name} must not hold batch norms: in train mode their output depends on the batch, "
                             f"so the rollout's and the update's log-probabilities and values would differ; build it "
                             f"with group norms (norm='group')")
    modes = policy_net.training, value_net.training
    policy_net.eval(), value_net.eval()
    try:
        device = next(policy_net.parameters()).device
        with torch.no_grad():
            probe = torch.zeros((2, *obs_shape), device=device)
            out, value = policy_net(probe), value_net(probe)
    finally:
        policy_net.train(modes[0]), value_net.train(modes[1])
    if not (isinstance(out, (tuple, list)) and len(out) == 2 and all(o.shape == (2, pixels) for o in out)):
        got = [tuple(o.shape) for o in out] if isinstance(out, (tuple, list)) else type(out).__name__
        raise ValueError(f"policy_net(obs) must return (logits_p, logits_s), each (B, {pixels}) for obs (B, "
                         f"*{obs_shape}), got {got}")
    if value.shape != (2,):
        raise ValueError(f"value_net(obs) must return values of shape (B,) for obs (B, *{obs_shape}), got "
                         f"{tuple(value.shape)}")


def _check_expert(expert_data, obs_shape: tuple, pixels: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        observations, actions = (np.asarray(a) for a in expert_data)
    except (TypeError, ValueError):
        raise ValueError(f"expert_data must be a pair (observations, actions) of arrays, got "
                         f"{type(expert_data).__name__}") from None
    n = len(observations)
    if n < 1 or observations.shape != (n, *obs_shape) or actions.shape != (n, 2):
        raise ValueError(f"expert_data must be observations (N, *{obs_shape}) and actions (N, 2) with N >= 1, got "
                         f"{observations.shape} and {actions.shape}")
    if not np.issubdtype(actions.dtype, np.integer) or actions.min() < 0 or actions.max() >= pixels:
        raise ValueError(f"expert_data's actions must be integer pixel indices in [0, {pixels}), got {actions.dtype} "
                         f"in [{actions.min()}, {actions.max()}]")
    return observations.astype(np.float32), actions.astype(np.int64)


def train_ppo(config: PPOConfig, env_config: EnvConfig | None, policy_net: nn.Module, value_net: nn.Module,
              expert_data=None, progress: bool = False,
              log: Callable[[int, dict], None] | None = None, resume: dict | None = None,
              on_update: Callable[[int, Callable[[], dict]], bool | None] | None = None,
              wrap_env: Callable[[GradingVectorEnv], object] | None = None,
              extra_loss: Callable[[int, torch.Tensor], dict | None] | None = None, extra_params=(),
              after_step: Callable[[], None] | None = None, workers=None) -> list[dict]:
    """Train ``policy_net`` and ``value_net`` in place with PPO on ``config.scenario`` under ``env_config``
    (``EnvConfig()`` for None); returns the metrics of every update (docs/training.md), also passed to
    ``log(step, metrics)`` as they come, ``step`` being the env steps taken so far.

    ``expert_data``, (observations (N, C, rows, cols), actions (N, 2)) as in ``dataset.Dataset``, adds
    ``config.bc_coef`` times the behaviour-cloning loss (``policies.bc.bc_loss``) on a minibatch of it to every
    PPO minibatch's loss; it is required when bc_coef > 0 and unused otherwise. Two runs with the same config
    give the same history (SPS and time aside) and the same weights when the nets were built alike, e.g. after
    the same ``torch.manual_seed``. ``progress`` shows a progress bar of updates on stderr.

    Checkpoint and resume (``policies.train``): ``on_update(iteration, snapshot)`` is called after every update;
    ``snapshot()`` returns the training state (``iteration``, ``global_step``, the optimizer's, the sampling
    generator's and torch's RNG states, the vector env's ``save_state()`` and the current observations), and a
    truthy return value stops the run there. ``resume``, such a state (with the nets' weights restored by the
    caller), continues the run from the update after it, as if it had never stopped; the history returned then
    holds the remaining updates only.

    Hooks of the hybrids (``policies.train``): ``wrap_env(venv)`` returns the env actually stepped (e.g. a
    ``policies.residual.ResidualReward`` around it, with the same ``reset``/``step``/``save_state``/
    ``restore_state``/``close``). ``extra_loss(iteration, obs_minibatch)`` returns None or a dict of scalar
    tensors: its ``"loss"`` is added to the minibatch's loss, its other entries are averaged into the metrics;
    ``extra_params`` (the extra loss's own parameters) join the optimizer, and ``after_step()`` runs after each
    optimizer step at which the extra loss ran (e.g. CURL's momentum update).

    ``workers`` (``policies.workers.RolloutPool``; None: the local ``RolloutWorker``) collects the rollouts in
    Ray actors instead, each stepping a shard of the envs; it builds its own envs (``wrap_env`` must be None)."""
    if not isinstance(config, PPOConfig):
        raise ValueError(f"config must be a PPOConfig, got {type(config).__name__}")
    env_config = EnvConfig() if env_config is None else env_config
    if not isinstance(env_config, EnvConfig):
        raise ValueError(f"env_config must be an EnvConfig or None, got {type(env_config).__name__}")
    if log is not None and not callable(log):
        raise ValueError(f"log must be None or a callable log(step, metrics), got {log!r}")
    if on_update is not None and not callable(on_update):
        raise ValueError(f"on_update must be None or a callable on_update(iteration, snapshot), got {on_update!r}")
    for name, hook in (("wrap_env", wrap_env), ("extra_loss", extra_loss), ("after_step", after_step)):
        if hook is not None and not callable(hook):
            raise ValueError(f"{name} must be None or a callable, got {hook!r}")
    extra_params = list(extra_params)
    if extra_params and extra_loss is None:
        raise ValueError("extra_params are only used with an extra_loss")
    if workers is not None and wrap_env is not None:
        raise ValueError("wrap_env must be None with workers (the pool wraps its own envs)")
    if resume is not None and not (isinstance(resume, dict) and _RESUME_KEYS <= set(resume)):
        raise ValueError(f"resume must be None or a training state with the keys {sorted(_RESUME_KEYS)}")
    obs_shape, pixels = env_config.observation.shape, env_config.observation.pixels
    _check_nets(policy_net, value_net, obs_shape, pixels)
    expert = bc_loss = None
    if config.bc_coef > 0:
        if expert_data is None:
            raise ValueError("expert_data must be given when bc_coef > 0 (the RL+BC loss needs the expert's "
                             "observations and actions)")
        expert = _check_expert(expert_data, obs_shape, pixels)
        from .bc import bc_loss  # only RL+BC needs it; here, as the local bc_loss is None without BC

    deterministic = (torch.are_deterministic_algorithms_enabled(),
                     torch.is_deterministic_algorithms_warn_only_enabled())
    torch.manual_seed(config.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    if workers is None:
        envs = GradingVectorEnv(config.num_envs, config.scenario, env_config, backend=config.backend,
                                arch=config.arch, storage=config.storage, autoreset_mode="same_step")  # final_obs
        collector = RolloutWorker(envs if wrap_env is None else wrap_env(envs), policy_net, value_net)
    else:
        collector = workers
    try:
        return _train(config, collector, policy_net, value_net, expert, bc_loss, progress, log, resume, on_update,
                      extra_loss, extra_params, after_step)
    finally:
        collector.close()
        torch.use_deterministic_algorithms(deterministic[0], warn_only=deterministic[1])


@dataclass
class Rollout:
    """One rollout of T steps of B envs: what PPO's update needs (``RolloutWorker.collect``)."""

    obs: torch.Tensor
    """(T, B, C, rows, cols) the observation each action was chosen from."""
    actions: torch.Tensor
    """(T, B, 2) int64 (p, s)."""
    logps: torch.Tensor
    values: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    final_values: torch.Tensor
    """(T, B) the value of the final observation where an episode truncated at step t (the bootstrap), else 0."""
    last_value: torch.Tensor
    """(B,) the value of the observation after the last step."""
    returns: list = field(default_factory=list)
    lengths: list = field(default_factory=list)
    ends: list = field(default_factory=list)
    """The return, length and (done, failed) of every episode that ended in the rollout."""

    @staticmethod
    def concat(parts: list[Rollout]) -> Rollout:
        """The rollouts of env shards side by side (shard i's envs after shard i - 1's), as one env batch."""
        tensors = {f.name: torch.cat([getattr(p, f.name) for p in parts], dim=0 if f.name == "last_value" else 1)
                   for f in dataclasses.fields(Rollout) if f.name not in ("returns", "lengths", "ends")}
        return Rollout(**tensors, **{k: [x for p in parts for x in getattr(p, k)] for k in ("returns", "lengths", "ends")})


class RolloutWorker:
    """Steps a vector env with the policy's draws and hands back each rollout. The local run's holds the
    learner's own nets and env; ``policies.workers`` puts one in each Ray actor, with copies of the nets that
    take the learner's weights before every rollout."""

    def __init__(self, envs, policy_net: nn.Module, value_net: nn.Module):
        self.envs, self.policy_net, self.value_net = envs, policy_net, value_net
        self.obs: torch.Tensor | None = None

    def reset(self, seed: int) -> None:
        """The first episodes: env i reset with seed + i."""
        obs, _ = self.envs.reset(seed=seed)
        self.obs = torch.as_tensor(obs, device=self._device())

    def save_state(self) -> tuple[dict, torch.Tensor]:
        """The env's state and the current observations, for the training state."""
        return self.envs.save_state(), self.obs.detach().cpu().clone()

    def restore_state(self, env_state: dict, obs: torch.Tensor) -> None:
        self.envs.restore_state(env_state)
        self.obs = torch.as_tensor(obs, device=self._device())

    def _device(self):
        return next(self.policy_net.parameters()).device

    def close(self) -> None:
        self.envs.close()

    def collect(self, num_steps: int, generator: torch.Generator, iteration: int = 0) -> Rollout:
        """T = ``num_steps`` steps of the B envs, the actions drawn with ``generator``. An env that ends is reset
        within the step (SAME_STEP); the value of its final observation is kept where it truncated, for the
        bootstrap. (``iteration`` is for the workers' pool, which seeds its shards' draws by it.)"""
        device, envs, obs = self._device(), self.envs, self.obs
        t_, b_ = num_steps, obs.shape[0]
        obs_buf = torch.zeros((t_, *obs.shape), device=device)
        actions = torch.zeros((t_, b_, 2), dtype=torch.long, device=device)
        logps, rewards, values, final_values = (torch.zeros((t_, b_), device=device) for _ in range(4))
        terminated, truncated = (torch.zeros((t_, b_), dtype=torch.bool, device=device) for _ in range(2))
        roll = Rollout(obs_buf, actions, logps, values, rewards, terminated, truncated, final_values,
                       torch.zeros(b_, device=device))
        for t in range(t_):
            obs_buf[t] = obs
            with torch.no_grad():
                logits_p, logits_s = self.policy_net(obs)
                values[t] = self.value_net(obs)
                actions[t] = sample_actions(logits_p, logits_s, generator)
                logps[t] = log_prob_entropy(logits_p, logits_s, actions[t])[0]
            obs_np, reward, term, trunc, info = envs.step(actions[t].cpu().numpy())
            rewards[t] = torch.as_tensor(reward, device=device)
            terminated[t] = torch.as_tensor(term, device=device)
            truncated[t] = torch.as_tensor(trunc, device=device)
            if trunc.any():
                with torch.no_grad():
                    final = torch.as_tensor(np.stack(info["final_obs"][trunc]), device=device)
                    final_values[t, torch.as_tensor(trunc, device=device)] = self.value_net(final)
            for i in np.flatnonzero(term | trunc):
                roll.returns.append(float(info["final_info"]["total_reward"][i]))
                roll.lengths.append(int(info["final_info"]["actions"][i]))
                roll.ends.append((bool(info["final_info"]["done"][i]), bool(info["final_info"]["failed"][i])))
            obs = torch.as_tensor(obs_np, device=device)
        with torch.no_grad():
            roll.last_value = self.value_net(obs)
        self.obs = obs
        return roll


_RESUME_KEYS = frozenset({"iteration", "global_step", "optimizer", "generator", "torch_rng", "env", "obs"})


def _train(config: PPOConfig, collector, policy_net: nn.Module, value_net: nn.Module, expert,
           bc_loss, progress: bool, log, resume: dict | None = None, on_update=None, extra_loss=None,
           extra_params=(), after_step=None) -> list[dict]:
    """The loop of ``train_ppo``, on a built ``RolloutWorker`` (or the workers' pool) and checked inputs;
    ``expert`` is None or the checked (observations, actions) arrays, with ``bc_loss``."""
    device = next(policy_net.parameters()).device
    generator = torch.Generator().manual_seed(config.seed)
    params = list({id(p): p for p in [*(p for net in (policy_net, value_net) for p in net.parameters()),
                                      *extra_params]}.values())
    optimizer = torch.optim.Adam(params, lr=config.lr, eps=1e-5)
    if expert is not None:
        expert_obs, expert_actions = (torch.as_tensor(a, device=device) for a in expert)

    t_, b_ = config.num_steps, config.num_envs
    collector.reset(config.seed)
    first, global_step = 1, 0
    if resume is not None:
        collector.restore_state(resume["env"], resume["obs"])
        optimizer.load_state_dict(resume["optimizer"])
        generator.set_state(resume["generator"])
        torch.set_rng_state(resume["torch_rng"])
        first, global_step = int(resume["iteration"]) + 1, int(resume["global_step"])
    history, start, start_step = [], time.perf_counter(), global_step
    label = "+".join(scenario_names(config.scenario))
    with ProgressBar(progress, f"ppo / {label}", config.num_iterations - first + 1) as advance:
        for iteration in range(first, config.num_iterations + 1):
            lr = config.lr * (1.0 - (iteration - 1.0) / config.num_iterations) if config.anneal_lr else config.lr
            for group in optimizer.param_groups:
                group["lr"] = lr

            roll = collector.collect(t_, generator, iteration)
            global_step += t_ * b_
            obs_buf, actions, logps, values = roll.obs, roll.actions, roll.logps, roll.values
            episode_returns, episode_lengths, episode_ends = roll.returns, roll.lengths, roll.ends
            next_values = torch.cat([values[1:], roll.last_value[None]])
            next_values = torch.where(roll.terminated | roll.truncated, roll.final_values, next_values)
            advantages, returns = gae(roll.rewards, values, next_values, roll.terminated, roll.truncated, config.gamma,
                                      config.gae_lambda)

            # Update: epochs of shuffled minibatches over the flattened batch.
            b_obs = obs_buf.reshape(-1, *obs_buf.shape[2:])
            b_actions, b_logps, b_adv = actions.reshape(-1, 2), logps.reshape(-1), advantages.reshape(-1)
            b_returns, b_values = returns.reshape(-1), values.reshape(-1)
            sums: dict[str, float] = {}
            minibatches = epochs = 0
            for _ in range(config.update_epochs):
                epochs += 1
                perm = torch.randperm(config.batch_size, generator=generator).to(device)
                epoch_kl = 0.0
                for mb in perm.split(config.minibatch_size):
                    logits_p, logits_s = policy_net(b_obs[mb])
                    new_logp, entropy = log_prob_entropy(logits_p, logits_s, b_actions[mb])
                    losses = ppo_losses(new_logp, b_logps[mb], b_adv[mb], value_net(b_obs[mb]), b_values[mb],
                                        b_returns[mb], entropy, config.clip_coef,
                                        config.clip_coef if config.clip_vloss else None, config.ent_coef,
                                        config.vf_coef, config.norm_adv)
                    loss = losses["loss"]
                    if expert is not None:
                        idx = torch.randint(len(expert_obs), (config.minibatch_size,), generator=generator).to(device)
                        losses["bc_loss"] = bc_loss(*policy_net(expert_obs[idx]), expert_actions[idx])
                        loss = loss + config.bc_coef * losses["bc_loss"]
                    extra = extra_loss(iteration, b_obs[mb]) if extra_loss is not None else None
                    if extra is not None:
                        loss = loss + extra["loss"]
                        losses.update((k, v) for k, v in extra.items() if k != "loss")
                    optimizer.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(params, config.max_grad_norm)
                    optimizer.step()
                    if extra is not None and after_step is not None:
                        after_step()
                    for key, value in losses.items():
                        sums[key] = sums.get(key, 0.0) + value.item()
                    minibatches += 1
                    epoch_kl += losses["approx_kl"].item()
                if config.target_kl is not None and epoch_kl / config.num_minibatches > config.target_kl:
                    break

            elapsed = time.perf_counter() - start
            metrics = {key: value / minibatches for key, value in sums.items()}
            metrics.update({
                "iteration": iteration, "step": global_step, "learning_rate": lr, "epochs": epochs,
                "explained_variance": explained_variance(b_values, b_returns),
                "episodes": len(episode_returns),
                "episode_return": float(np.mean(episode_returns)) if episode_returns else math.nan,
                "episode_length": float(np.mean(episode_lengths)) if episode_lengths else math.nan,
                # the shares of the episodes that ended in this rollout: done (graded) and failed
                "episode_done": float(np.mean([d for d, _ in episode_ends])) if episode_ends else math.nan,
                "episode_failed": float(np.mean([f for _, f in episode_ends])) if episode_ends else math.nan,
                "SPS": (global_step - start_step) / elapsed, "time": elapsed,
            })
            history.append(metrics)
            if log is not None:
                log(global_step, metrics)
            advance()
            if on_update is not None:
                def snapshot(iteration=iteration, global_step=global_step) -> dict:
                    env, obs = collector.save_state()
                    return {"iteration": iteration, "global_step": global_step, "optimizer": optimizer.state_dict(),
                            "generator": generator.get_state(), "torch_rng": torch.get_rng_state(),
                            "env": env, "obs": obs}
                if on_update(iteration, snapshot):
                    break
    return history
