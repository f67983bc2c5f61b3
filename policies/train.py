"""``agpnet train``: one training run of a learner in a run folder, with TensorBoard logs,
atomic checkpoints and ``--resume``.

Algorithms (``ALGOS``) compose from parts, each loss in its one place: ``bc`` (behaviour cloning on an expert
dataset; without ``rl`` its steps are gradient steps), ``rl`` (PPO, ``policies.ppo``; its steps are env steps;
with ``bc``, plus ``bc_coef`` times the BC loss on the dataset), ``cl`` (``cl_coef`` times CURL's loss on the
policy's encoder, ``policies.curl``, every ``cl_every`` updates; by default it trains the embedding layer only)
and ``res`` (PPO on the residual reward against SnP, ``policies.residual``).
The run folder ``out`` holds:

- ``config.json``: the full ``TrainConfig``, the ``EnvConfig`` trained on and the PPO settings (atomic);
- ``checkpoint.pt``: the policy (``checkpoint.save_checkpoint``; ``agpnet evaluate --policy`` reads it), and for
  RL ``value.pt``, the value net, in the same format;
- ``training_state.pt``: what ``--resume`` needs (nets, optimizer, update counter, RNG states, the vector env's
  ``save_state()``); a torch pickle of our own writing, read with ``weights_only=False``;
- ``tb/``: TensorBoard event files, CleanRL's metric names.

Every ``checkpoint_every`` updates (and at the end, and at ``stop_after``) the checkpoint, then the training
state, are written atomically; a killed run resumed with ``resume=True`` continues from the last training state
and ends with the weights an uninterrupted run would have (on the CPU, same versions). See docs/training.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agpnet_taichi.checks import is_int, is_number
from agpnet_taichi.env import EnvConfig
from agpnet_taichi.env.dataset import concat_datasets, dataset_noise, load_dataset
from agpnet_taichi.env.scenarios import SCENARIOS
from agpnet_taichi.env.uncertainty import NoiseConfig
from agpnet_taichi.io import atomic_write, config_dict, config_difference, jsonable
from agpnet_taichi.kernels import STORAGES
from agpnet_taichi.progress import ProgressBar
from agpnet_taichi.sim.soil_sim import ARCHS, BACKENDS

from .bc import BCLoop, action_agreement, predict_holdout, split_episodes
from .checkpoint import load_checkpoint, save_checkpoint
from .curl import CURL, MAX_PAD, SCOPES, HeightMapAugment
from .networks import NORMS, OUTSIDE_CHANNEL, VARIANTS, PolicyNet, ValueNet, allowed_pixels, check_lambda_sigma
from .ppo import PPOConfig, train_ppo
from .residual import ResidualReward
from .snp import SnPPolicy
from .workers import RolloutPool

ALGOS = ("bc", "bc+cl", "rl", "rl+bc", "rl+bc+cl", "rl+bc+cl+res", "rl+bc+res", "rl+cl", "rl+res")
STATE_FORMAT = "agpnet-training-state"
STATE_VERSION = 1
CONFIG_FILE, CHECKPOINT_FILE, VALUE_FILE, STATE_FILE, TB_DIR = ("config.json", "checkpoint.pt", "value.pt",
                                                               "training_state.pt", "tb")


def parts(algo: str) -> frozenset:
    """The parts of an algo: ``"rl+bc+cl"`` -> {"rl", "bc", "cl"}."""
    return frozenset(algo.split("+"))


def is_rl(algo: str) -> bool:
    return "rl" in parts(algo)


def _option(default=dataclasses.MISSING, help: str = "", **cli):
    """A field of ``TrainConfig`` and its ``agpnet train`` flag (``cli`` builds the flags from these): the help,
    and argparse's ``choices`` and ``nargs``, ``kind`` "positive" for an integer >= 1 and ``type`` where the
    default is None. The flag's help gets "(default X)" from the default; a None default says its meaning in the
    help."""
    return dataclasses.field(default=default, metadata={"help": help, **cli})


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of ``agpnet train``; ``check_config`` validates it (field by field and together). Each
    field's help is its ``agpnet train`` flag's."""

    algo: str = _option(help=", ".join(ALGOS))
    out: str = _option(help="run folder (runs/NAME)")
    total_steps: int = _option(help="bc: gradient steps; rl, rl+bc: env steps (at least num-envs * num-steps)",
                               type=int)
    scenario: str | tuple[str, ...] = _option(
        "random", "rl: training scenario, or several to train on together (env i plays the (i mod n)-th: "
                  "PPOConfig.scenario)", choices=SCENARIOS, nargs="+")
    dataset: str | tuple[str, ...] | None = _option(
        None, "expert dataset (.npz, agpnet collect), or several to train on together (DAgger's aggregate, all "
              "under one config); required for the algos with bc, refused for the others", nargs="+")
    seed: int = _option(0, "seeds the weights, the envs, the sampling and the shuffling")
    backend: str = _option("taichi", "soil simulator", choices=BACKENDS)
    storage: str = _option("ndarray", "height grids", choices=STORAGES)
    arch: str = _option("auto", "Taichi architecture", choices=ARCHS)
    num_envs: int = _option(8, "rl: sites stepped together", kind="positive")
    num_steps: int = _option(64, "rl: steps per env and rollout", kind="positive")
    num_minibatches: int = _option(4, "rl: minibatches per epoch", kind="positive")
    update_epochs: int = _option(4, "rl: epochs per batch", kind="positive")
    max_actions: int | None = _option(None, "truncate episodes after this many actions (default: EnvConfig's for "
                                            "rl, the dataset's for bc and rl+bc)", kind="positive")
    policy_net: str = _option("yolo", "policy encoder", choices=VARIANTS)
    value_net: str = _option("resnet", "rl: value encoder", choices=VARIANTS)
    lambda_sigma: float = _option(3.0, "Gaussian prior's sigma factor in [1, 4]")
    outside_mask: bool = _option(True, "let the policy's heads choose pixels at least half outside the site (the "
                                       "paper's; by default they get probability 0, in training and acting: "
                                       "PolicyNet.outside_mask)")
    lr: float | None = _option(None, "learning rate (default: bc 1e-3 with AdamW, as BCConfig; rl 2.5e-4 with "
                                     "Adam, as PPOConfig)", type=float)
    bc_coef: float = _option(1.0, "rl+bc: weight l_b of the BC loss (PPOConfig.bc_coef)")
    batch_size: int = _option(64, "bc: steps per gradient step", kind="positive")
    holdout: float = _option(0.2, "bc: share of the dataset's episodes held out for the eval/ metrics")
    checkpoint_every: int = _option(10, "write the checkpoint and training state every K updates (bc: gradient "
                                        "steps)", kind="positive")
    cl_every: int | None = _option(None, "+cl: add the CURL loss at updates 1, 1 + K, 1 + 2K, ... (all of such "
                                         "an update's minibatches; default 1)", type=int)
    cl_coef: float | None = _option(None, "+cl: weight of the CURL loss (default 1)", type=float)
    cl_scope: str | None = _option(None, "+cl: what the CURL loss trains: the embedding layer (the paper's: "
                                         "encoder.embed only) or the whole policy encoder (default embedding)",
                                   choices=SCOPES)
    cl_pad: int | None = _option(None, "+cl: the augmentation's shift, pixels each way (HeightMapAugment's pad; "
                                       "default 2; 0: no shift)", type=int)
    cl_noise: float | None = _option(None, "+cl: the augmentation's height-offset standard deviation, channel-0 "
                                           "units (default 0)", type=float)
    cl_momentum: float | None = _option(None, "+cl: the key encoder's momentum, in [0, 1) (default 0.95)",
                                        type=float)
    norm: str | None = _option(None, "networks' normalization (default: batch for bc, group for rl; rl refuses "
                                     "batch). Train bc with group to fine-tune its checkpoint with rl (--init)",
                               choices=NORMS)
    init: str | None = _option(None, "policy checkpoint whose weights start the policy (e.g. a bc run's trained "
                                     "with --norm group, to fine-tune with rl+bc): a PolicyNet made for the same "
                                     "EnvConfig with the same policy net, lambda sigma, norm and outside mask",
                               type=str)
    workers: int | None = _option(None, "rl: collect the rollouts in this many Ray actors, each stepping a shard of "
                                        "the envs (policies.workers; --ray gives the cluster, default a local one; "
                                        "1 equals the local run bit for bit)", kind="positive", type=int)
    noise: NoiseConfig = NoiseConfig()
    """rl*: the noise of the env PPO steps in (``--pose-noise``, ``--height-noise``; ``NoiseConfig.wrap_vector``).
    Refused for bc and bc+cl, which step no env (their observations are the dataset's, collected under whatever
    noise ``agpnet collect`` was given), and for +res (the residual reward peeks at SnP's action on the bare
    vector env, which would not see the noise)."""

    @property
    def datasets(self) -> tuple[str, ...]:
        """``dataset`` as a tuple of paths (empty when None)."""
        if self.dataset is None:
            return ()
        return (self.dataset,) if isinstance(self.dataset, (str, os.PathLike)) else tuple(self.dataset)

    @property
    def norm_used(self) -> str:
        return self.norm if self.norm is not None else ("group" if is_rl(self.algo) else "batch")

    @property
    def cl_period(self) -> int:
        return 1 if self.cl_every is None else self.cl_every

    @property
    def cl_weight(self) -> float:
        return 1.0 if self.cl_coef is None else float(self.cl_coef)

    @property
    def cl_settings(self) -> dict:
        """The CURL settings used: ``scope``, ``pad``, ``height_noise``, ``momentum`` (the defaults filled in)."""
        return {"scope": "embedding" if self.cl_scope is None else self.cl_scope,
                "pad": 2 if self.cl_pad is None else int(self.cl_pad),
                "height_noise": 0.0 if self.cl_noise is None else float(self.cl_noise),
                "momentum": 0.95 if self.cl_momentum is None else float(self.cl_momentum)}


def total_updates(config: TrainConfig) -> int:
    """Updates of the run: gradient steps for bc, PPO iterations (total_steps // batch) for rl."""
    return config.total_steps if not is_rl(config.algo) else config.total_steps // (config.num_envs * config.num_steps)


def _env_config(config: TrainConfig, dataset):
    env_config = dataset.env_config() if dataset is not None else EnvConfig()
    if config.max_actions is not None:
        env_config = dataclasses.replace(env_config, max_actions=config.max_actions)
    return env_config


def _ppo_config(config: TrainConfig):
    return PPOConfig(num_envs=config.num_envs, num_steps=config.num_steps, total_steps=config.total_steps,
                     lr=2.5e-4 if config.lr is None else config.lr, num_minibatches=config.num_minibatches,
                     update_epochs=config.update_epochs, seed=config.seed,
                     bc_coef=config.bc_coef if "bc" in parts(config.algo) else 0.0, scenario=config.scenario,
                     backend=config.backend, storage=config.storage, arch=config.arch)


def stored_config(stored) -> dict:
    """A ``config.json`` as ``full_config`` writes it today: a run written before the noise setting existed ran
    without noise, and one written before rollout workers ran without them (``train.noise`` and
    ``train.workers`` filled in), so that it still resumes and compares equal."""
    if isinstance(stored, dict) and isinstance(stored.get("train"), dict):
        added = {"noise": NoiseConfig().to_dict(), "workers": None}
        stored = {**stored, "train": {**added, **stored["train"]}}
    return stored


def full_config(config: TrainConfig, env_config) -> dict:
    """What ``config.json`` holds: the train config, the env config and (rl) the PPO config."""
    out = {"format": "agpnet-train-config", "train": dataclasses.asdict(config), "env": config_dict(env_config)}
    if is_rl(config.algo):
        out["ppo"] = dataclasses.asdict(_ppo_config(config))
    return jsonable(out, "config")


@dataclass
class Prepared:
    config: TrainConfig
    env_config: object
    dataset: object
    ppo_config: object
    full: dict
    resume_state: dict | None
    dataset_noise: tuple = ()
    """The ``NoiseConfig`` each dataset was collected under, in ``config.datasets``' order."""


def check_noise(config: TrainConfig) -> None:
    """Refuse a noise the algo cannot train under, naming the flags (``check_config`` calls it; so does
    ``reproduce.check_run``, whose probe of an rl algo drops its other parts)."""
    if not isinstance(config.noise, NoiseConfig):
        raise ValueError(f"noise must be an uncertainty.NoiseConfig, got {type(config.noise).__name__}")
    if config.noise.active and not is_rl(config.algo):
        raise ValueError(f"{', '.join(config.noise.flags())}: {config.algo} steps no env, it learns from the "
                         f"dataset's observations; collect the dataset under the noise instead (agpnet collect "
                         f"{' '.join(config.noise.flags())} ...)")
    if config.noise.active and "res" in parts(config.algo):
        raise ValueError(f"{', '.join(config.noise.flags())}: {config.algo} cannot train under noise: the residual "
                         f"reward peeks at SnP's action on the bare vector env, which the noise wrappers would "
                         f"not reach; use an algo without +res")


def check_workers(config: TrainConfig) -> None:
    """Refuse rollout workers where they cannot run (``check_config`` calls it)."""
    if config.workers is None:
        return
    if not (is_int(config.workers) and config.workers >= 1):
        raise ValueError(f"workers must be None or an integer >= 1, got {config.workers!r}")
    if not is_rl(config.algo):
        raise ValueError(f"--workers: {config.algo} steps no env; only the rl algos collect rollouts")
    if "res" in parts(config.algo):
        raise ValueError(f"--workers: {config.algo}'s residual reward peeks at SnP's action on the learner's env; "
                         f"use an algo without +res")
    if is_int(config.num_envs) and config.workers > config.num_envs:
        raise ValueError(f"workers must be at most num_envs ({config.num_envs}), got {config.workers}")


def check_config(config: TrainConfig, resume: bool = False) -> Prepared:
    """Validate everything before anything is written; every problem is a ValueError with a clear message."""
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
    if config.algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {config.algo!r}")
    if not (is_int(config.total_steps) and config.total_steps >= 1):
        raise ValueError(f"total_steps must be an integer >= 1, got {config.total_steps!r}")
    for f in dataclasses.fields(TrainConfig):  # the declared choices and positive integers of the set fields
        value, required = getattr(config, f.name), f.default is not None
        values = value if f.metadata.get("nargs") and isinstance(value, tuple) else (value,)
        if required and f.metadata.get("choices") is not None and any(v not in f.metadata["choices"]
                                                                       for v in values):
            raise ValueError(f"{f.name} must be one of {tuple(f.metadata['choices'])}, got {value!r}")
        if required and f.metadata.get("kind") == "positive" and not (is_int(value) and value >= 1):
            raise ValueError(f"{f.name} must be an integer >= 1, got {value!r}")
    if not (is_int(config.seed) and 0 <= config.seed < 2**63):
        raise ValueError(f"seed must be an integer in [0, 2^63), got {config.seed!r}")
    if config.max_actions is not None and not (is_int(config.max_actions) and config.max_actions >= 1):
        raise ValueError(f"max_actions must be None or an integer >= 1, got {config.max_actions!r}")
    check_lambda_sigma(config.lambda_sigma)
    if not isinstance(config.outside_mask, bool):
        raise ValueError(f"outside_mask must be a bool, got {config.outside_mask!r}")
    if config.lr is not None and not (isinstance(config.lr, (int, float)) and math.isfinite(config.lr)
                                      and config.lr > 0):
        raise ValueError(f"lr must be None or a finite number > 0, got {config.lr!r}")
    if not (isinstance(config.holdout, (int, float)) and 0 <= config.holdout < 1):
        raise ValueError(f"holdout must be a number in [0, 1), got {config.holdout!r}")
    check_noise(config)
    check_workers(config)

    dataset = None
    if config.cl_every is not None and not (is_int(config.cl_every) and config.cl_every >= 1):
        raise ValueError(f"cl_every must be None or an integer >= 1, got {config.cl_every!r}")
    if config.cl_coef is not None and not (isinstance(config.cl_coef, (int, float)) and math.isfinite(config.cl_coef)
                                           and config.cl_coef > 0):
        raise ValueError(f"cl_coef must be None or a finite number > 0, got {config.cl_coef!r}")
    if config.cl_scope is not None and config.cl_scope not in SCOPES:
        raise ValueError(f"cl_scope must be None or one of {SCOPES}, got {config.cl_scope!r}")
    if config.cl_pad is not None and not (is_int(config.cl_pad) and 0 <= config.cl_pad <= MAX_PAD):
        raise ValueError(f"cl_pad must be None or an integer in [0, {MAX_PAD}] (pixels), got {config.cl_pad!r}")
    if config.cl_noise is not None and not (is_number(config.cl_noise) and 0 <= config.cl_noise <= 1):
        raise ValueError(f"cl_noise must be None or a number in [0, 1] (channel-0 units), got {config.cl_noise!r}")
    if config.cl_momentum is not None and not (is_number(config.cl_momentum) and 0 <= config.cl_momentum < 1):
        raise ValueError(f"cl_momentum must be None or a number in [0, 1), got {config.cl_momentum!r}")
    given = [flag for flag, value in (("--cl-every", config.cl_every), ("--cl-coef", config.cl_coef),
                                      ("--cl-scope", config.cl_scope), ("--cl-pad", config.cl_pad),
                                      ("--cl-noise", config.cl_noise), ("--cl-momentum", config.cl_momentum))
             if value is not None]
    if "cl" not in parts(config.algo) and given:
        raise ValueError(f"{', '.join(given)}: only used by the algos with +cl, not {config.algo!r}")
    if "cl" in parts(config.algo):
        small = config.batch_size if not is_rl(config.algo) else config.num_envs * config.num_steps // max(
            config.num_minibatches, 1)
        if small < 2:
            raise ValueError(f"+cl needs batches of at least 2 observations (CURL's negatives), got {small} "
                             f"({'--batch-size' if not is_rl(config.algo) else 'the PPO minibatch'})")

    if config.norm is not None and config.norm not in NORMS:
        raise ValueError(f"norm must be None or one of {NORMS}, got {config.norm!r}")
    if is_rl(config.algo) and config.norm_used == "batch":
        raise ValueError("norm 'batch' cannot train with rl: batch norm gives one action two log-probabilities "
                         "(rollout and update); use 'group'")
    dataset, noises = None, ()
    if "bc" in parts(config.algo):
        if config.dataset is None:
            raise ValueError(f"--dataset is required for algo {config.algo!r} (the expert's dataset, agpnet collect)")
        if not all(isinstance(d, (str, os.PathLike)) for d in config.datasets) or not config.datasets:
            raise ValueError(f"dataset must be a path or a list of paths, got {config.dataset!r}")
        for path in config.datasets:
            if not Path(path).is_file():
                raise ValueError(f"dataset {path}: no such file")
        loaded = [load_dataset(path) for path in config.datasets]
        noises = tuple(dataset_noise(d) for d in loaded)
        dataset = concat_datasets(loaded)
        if config.outside_mask:
            _check_labels_allowed(dataset, config.datasets)
    elif config.dataset is not None:
        raise ValueError(f"--dataset is only used by the algos with bc; {config.algo} trains without expert data")
    env_config = _env_config(config, dataset)
    if config.init is not None:
        _init_weights(config, env_config)  # refused here, before anything is written
    ppo_config = _ppo_config(config) if is_rl(config.algo) else None  # validates the PPO settings together
    if not is_rl(config.algo) and config.holdout > 0 and dataset.episodes() < 2:
        raise ValueError(f"holdout > 0 needs at least 2 episodes in the dataset, got {dataset.episodes()}")
    full = full_config(config, env_config)

    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out must be a folder (or not exist yet), got the file {out}")
    stored_path = out / CONFIG_FILE
    resume_state = None
    if resume:
        if not stored_path.is_file() or not (out / STATE_FILE).is_file():
            raise ValueError(f"--resume: {out} holds no run to resume ({CONFIG_FILE} and {STATE_FILE} needed)")
        stored = stored_config(json.loads(stored_path.read_text()))
        diff = config_difference(stored, full)
        if diff:
            raise ValueError(f"--resume: {out} holds a run with another config ({diff}); resume it with the same "
                             f"arguments")
        resume_state = torch.load(out / STATE_FILE, map_location="cpu", weights_only=False)
        if not (isinstance(resume_state, dict) and resume_state.get("format") == STATE_FORMAT
                and resume_state.get("format_version") == STATE_VERSION):
            raise ValueError(f"{out / STATE_FILE}: not an {STATE_FORMAT} file of version {STATE_VERSION}")
    elif stored_path.exists():
        raise ValueError(f"out {out} already holds a run ({CONFIG_FILE}); pass --resume to continue it, or choose "
                         f"another folder")
    return Prepared(config, env_config, dataset, ppo_config, full, resume_state, noises)


def _check_labels_allowed(dataset, paths) -> None:
    """Refuse expert labels on pixels the outside mask gives probability 0: each would cost about -MASKED_LOGIT
    in the BC loss and swamp it."""
    obs = dataset.observations
    if obs.ndim != 4 or obs.shape[1] <= OUTSIDE_CHANNEL:
        return  # PolicyNet refuses the mask for such observations, naming the channel
    allowed = allowed_pixels(torch.from_numpy(np.ascontiguousarray(obs[:, OUTSIDE_CHANNEL]))).numpy()
    rows = np.arange(len(allowed))
    actions = dataset.actions
    bad = np.flatnonzero(~(allowed[rows, actions[:, 0]] & allowed[rows, actions[:, 1]]))
    if len(bad):
        raise ValueError(f"dataset {', '.join(map(str, paths))}: {len(bad)} of {len(rows)} expert actions (e.g. "
                         f"row {int(bad[0])}) choose a pixel at least half outside the site, which the outside mask "
                         f"gives probability 0; train with --no-outside-mask (outside_mask=False) or drop those rows")


def _init_weights(config: TrainConfig, env_config) -> dict:
    """The state dict of the ``init`` checkpoint, checked against the policy this run builds."""
    if not isinstance(config.init, (str, os.PathLike)):
        raise ValueError(f"init must be None or the path of a policy checkpoint, got {config.init!r}")
    net, _ = load_checkpoint(config.init, config=env_config)
    with torch.random.fork_rng(devices=[]):  # the probe net must not move the seeded RNG the run builds from
        want = PolicyNet.for_config(env_config, config.policy_net, config.lambda_sigma, norm=config.norm_used,
                                    outside_mask=config.outside_mask)
    if not isinstance(net, PolicyNet) or net.constructor_args() != want.constructor_args():
        got = net.constructor_args() if isinstance(net, PolicyNet) else type(net).__name__
        raise ValueError(f"init {config.init}: a policy made as {got}, but this run builds "
                         f"{want.constructor_args()} (policy_net, lambda_sigma, norm and outside_mask must match)")
    return net.state_dict()


def _build_nets(config: TrainConfig, env_config):
    torch.manual_seed(config.seed)
    rl, norm = is_rl(config.algo), config.norm_used
    policy = PolicyNet.for_config(env_config, config.policy_net, config.lambda_sigma, norm=norm,
                                  outside_mask=config.outside_mask)
    if config.init is not None:
        policy.load_state_dict(_init_weights(config, env_config))
    value = ValueNet.for_config(env_config, config.value_net, norm=norm) if rl else None
    curl = None
    if "cl" in parts(config.algo):  # built here, from the seeded global RNG, before any state is restored
        cl = config.cl_settings
        curl = CURL(policy.encoder, momentum=cl["momentum"], scope=cl["scope"],
                    augment=HeightMapAugment(pad=cl["pad"], height_noise=cl["height_noise"], seed=config.seed))
    return policy, value, curl


class _Run:
    """The run folder's writers: TensorBoard, checkpoints, training state."""

    def __init__(self, prep: Prepared, policy, value, purge_step: int | None, curl=None):
        # tensorboard loads on first use: the parsers import this module (TrainConfig)
        from torch.utils.tensorboard import SummaryWriter

        self.prep, self.out = prep, Path(prep.config.out)
        self.policy, self.value, self.curl = policy, value, curl
        self.writer = SummaryWriter(str(self.out / TB_DIR), purge_step=purge_step)

    def scalars(self, step: int, values: dict) -> None:
        for key, value in values.items():
            if value is not None and math.isfinite(float(value)):
                self.writer.add_scalar(key, float(value), step)

    def save(self, update: int, algo_state: dict) -> None:
        cfg, total = self.prep.config, total_updates(self.prep.config)
        meta = {"algo": cfg.algo, "update": update, "total_updates": total, "complete": update >= total,
                "train": self.prep.full["train"],
                # what the policy learned under (evaluate.trained_noise): the env's noise (rl), the datasets' (bc)
                "noise": {"env": cfg.noise.to_dict(), "datasets": [n.to_dict() for n in self.prep.dataset_noise]}}
        save_checkpoint(self.out / CHECKPOINT_FILE, self.policy, meta, config=self.prep.env_config)
        if self.value is not None:
            save_checkpoint(self.out / VALUE_FILE, self.value, meta, config=self.prep.env_config)
        state = {"format": STATE_FORMAT, "format_version": STATE_VERSION, "algo": cfg.algo, "update": update,
                 "total_updates": total, "policy": self.policy.state_dict(),
                 "value": self.value.state_dict() if self.value is not None else None,
                 "curl": None if self.curl is None else {"module": self.curl.state_dict(),
                                                         "augment_rng": self.curl.augment.generator.get_state()},
                 "numpy_rng": np.random.get_state(), "torch_rng": torch.get_rng_state(), **algo_state}
        atomic_write(self.out / STATE_FILE, lambda tmp: torch.save(state, tmp))
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def train(config: TrainConfig, resume: bool = False, progress: bool = False, stop_after: int | None = None,
          prepared: Prepared | None = None, ray: str = "auto") -> dict:
    """Run (or, with ``resume``, continue) the training ``config`` describes; ``stop_after`` stops once the update
    counter reaches it (writing the checkpoint and the training state there), as a kill after a checkpoint
    would. Returns a summary: ``out``, ``update``, ``total_updates``, ``complete`` and the last metrics.
    ``prepared``: what ``check_config(config, resume)`` returned (so the dataset is not read twice). ``ray``: the
    Ray cluster of ``config.workers`` (``ray_cluster.connect``; "auto": a local one)."""
    prep = prepared if prepared is not None and prepared.config == config else check_config(config, resume)
    if stop_after is not None and not (is_int(stop_after) and stop_after >= 1):
        raise ValueError(f"stop_after must be None or an integer >= 1, got {stop_after!r}")
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        atomic_write(out / CONFIG_FILE, lambda tmp: Path(tmp).write_text(json.dumps(prep.full, indent=2) + "\n"))
    policy, value, curl = _build_nets(config, prep.env_config)
    state = prep.resume_state
    done = 0
    if state is not None:
        policy.load_state_dict(state["policy"])
        if value is not None:
            value.load_state_dict(state["value"])
        if curl is not None:
            curl.load_state_dict(state["curl"]["module"])
            curl.augment.generator.set_state(state["curl"]["augment_rng"])
        np.random.set_state(state["numpy_rng"])
        torch.set_rng_state(state["torch_rng"])
        done = int(state["update"])
    total = total_updates(config)
    if done >= total:
        return {"out": str(out), "update": done, "total_updates": total, "complete": True, "metrics": {}}
    run = _Run(prep, policy, value, purge_step=None if state is None else _step_of(config, done) + 1, curl=curl)
    threads = torch.get_num_threads()
    try:
        if not is_rl(config.algo):
            summary = _train_bc(prep, run, state, progress, stop_after)
        else:
            summary = _train_rl(prep, run, state, progress, stop_after, ray)
    finally:
        run.close()
        torch.set_num_threads(threads)
    return {"out": str(out), "total_updates": total, **summary}


def _step_of(config: TrainConfig, update: int) -> int:
    """The TensorBoard step of an update: gradient steps for bc, env steps for rl."""
    return update if not is_rl(config.algo) else update * config.num_envs * config.num_steps


def _train_rl(prep: Prepared, run: _Run, state: dict | None, progress: bool, stop_after: int | None,
              ray: str = "auto") -> dict:
    config, every, total = prep.config, prep.config.checkpoint_every, total_updates(prep.config)
    expert = (prep.dataset.observations, prep.dataset.actions) if "bc" in parts(config.algo) else None
    last: dict = {}
    names = {"learning_rate": "charts/learning_rate", "value_loss": "losses/value_loss",
             "policy_loss": "losses/policy_loss", "entropy": "losses/entropy", "old_approx_kl": "losses/old_approx_kl",
             "approx_kl": "losses/approx_kl", "clipfrac": "losses/clipfrac",
             "explained_variance": "losses/explained_variance", "SPS": "charts/SPS",
             "episode_return": "charts/episodic_return", "episode_length": "charts/episodic_length",
             "episode_done": "charts/episodic_done", "episode_failed": "charts/episodic_failed",
             "bc_loss": "losses/bc_loss", "epochs": "charts/epochs", "curl_loss": "losses/curl_loss",
             "env_reward": "charts/env_reward", "expert_reward": "charts/expert_reward",
             "restarts": "workers/restarts"}
    hooks, residual = {}, []
    if run.curl is not None:
        curl, period, weight = run.curl, config.cl_period, config.cl_weight

        def extra_loss(iteration: int, obs: torch.Tensor) -> dict | None:
            if (iteration - 1) % period:
                return None
            cl = curl.loss(obs)
            return {"loss": weight * cl, "curl_loss": cl.detach()}

        hooks = {"extra_loss": extra_loss, "extra_params": curl.own_parameters(), "after_step": curl.update_key}
    if "res" in parts(config.algo):
        class Recording(ResidualReward):
            """The residual reward, summing the env's and the expert's rewards of its steps for the charts."""

            sums = (0.0, 0.0, 0)

            def step(self, actions):
                out = super().step(actions)
                env, expert, n = self.sums
                self.sums = (env + float(np.sum(out[4]["env_reward"])),
                             expert + float(np.sum(out[4]["expert_reward"])), n + len(out[4]["env_reward"]))
                return out

            def drain(self) -> dict:
                """The mean env and expert reward per env step since the last drain."""
                (env, expert, n), self.sums = self.sums, (0.0, 0.0, 0)
                return {"env_reward": env / n, "expert_reward": expert / n} if n else {}

        def wrap_env(venv):
            env = Recording(venv, SnPPolicy(prep.env_config))
            residual.append(env)
            return env

        hooks["wrap_env"] = wrap_env
    elif config.noise.active and config.workers is None:  # check_config refuses noise with +res
        hooks["wrap_env"] = config.noise.wrap_vector
    pool = None
    if config.workers is not None:  # the workers wrap their own envs with the noise
        pool = RolloutPool(ray, config.workers, prep.ppo_config, prep.env_config, run.policy, run.value,
                           config.noise)
        hooks["workers"] = pool

    def log(step: int, metrics: dict) -> None:
        if residual:
            metrics = {**metrics, **residual[0].drain()}
        if pool is not None:
            metrics = {**metrics, "restarts": pool.restarts}
        last.clear()
        last.update(metrics)
        run.scalars(step, {tb: metrics.get(key) for key, tb in names.items()})

    def on_update(iteration: int, snapshot) -> bool:
        stop = stop_after is not None and iteration >= stop_after
        if iteration % every == 0 or iteration == total or stop:
            run.save(iteration, {"ppo": snapshot()})
        last["iteration"] = iteration
        return stop

    train_ppo(prep.ppo_config, prep.env_config, run.policy, run.value, expert_data=expert, progress=progress,
              log=log, resume=None if state is None else state["ppo"], on_update=on_update, **hooks)
    update = int(last.get("iteration", state["update"] if state else 0))
    return {"update": update, "complete": update >= total, "metrics": dict(last)}


def _train_bc(prep: Prepared, run: _Run, state: dict | None, progress: bool, stop_after: int | None) -> dict:
    config, data, net = prep.config, prep.dataset, run.policy
    total, every = total_updates(config), config.checkpoint_every
    lr = 1e-3 if config.lr is None else config.lr
    rng = np.random.default_rng(config.seed)
    train_eps, hold_eps = split_episodes(data.episodes(), config.holdout, rng)
    obs = torch.from_numpy(np.ascontiguousarray(data.observations))
    actions = torch.from_numpy(np.ascontiguousarray(data.actions))
    train_rows = np.flatnonzero(np.isin(data.episode, train_eps))
    hold_rows = np.flatnonzero(np.isin(data.episode, hold_eps))
    curl = run.curl
    opt = torch.optim.AdamW([*net.parameters(), *(curl.own_parameters() if curl is not None else ())], lr=lr,
                            weight_decay=1e-4)

    def curl_loss(step: int, batch: torch.Tensor):
        # CL at updates 1, 1 + k, ...; not on an epoch's last batch if it holds one step (no negatives)
        if curl is None or step % config.cl_period != 0 or len(batch) < 2:
            return None
        loss = curl.loss(batch)
        return config.cl_weight * loss, {"losses/curl_loss": float(loss.detach())}

    loop = BCLoop(net, obs, actions, train_rows, rng, opt, config.batch_size, curl_loss,
                  None if curl is None else curl.update_key)
    if state is not None:
        loop.load(state["bc"], state["update"])

    def evaluate() -> dict:
        if not len(hold_rows):
            return {}
        loss, chosen = predict_holdout(net, obs[hold_rows], actions[hold_rows], max(config.batch_size, 256))
        agree = action_agreement(chosen, actions[hold_rows].numpy(), prep.env_config.observation.pixel_grid)
        return {"eval/holdout_loss": loss, **{f"eval/{k}": v for k, v in agree.items()}}

    metrics: dict = {}
    start, first = time.perf_counter(), loop.step
    with ProgressBar(progress, f"bc / {' + '.join(Path(d).name for d in config.datasets)}",
                     total - loop.step) as advance:
        while loop.step < total:
            metrics = loop.run_step()[0]
            step = loop.step
            metrics.update({"charts/learning_rate": lr,
                            "charts/SPS": (step - first) / max(time.perf_counter() - start, 1e-9)})
            stop = stop_after is not None and step >= stop_after
            if step % every == 0 or step == total or stop:
                metrics.update(evaluate())
                run.scalars(step, metrics)
                run.save(step, {"bc": loop.state()})
            else:
                run.scalars(step, metrics)
            advance()
            if stop:
                break
    net.eval()
    return {"update": loop.step, "complete": loop.step >= total, "metrics": metrics}


__all__ = ["ALGOS", "TrainConfig", "check_config", "full_config", "stored_config", "total_updates", "train"]
