"""``agpnet reproduce``: the paper's runs and tables end to end (Table I and the ablation study of the Experiments section).

``reproduce table`` trains every algorithm of ``policies.train.ALGOS`` (or a subset) into ``DIR/runs/``,
evaluates every checkpoint and SnP on the same seeded episodes and writes the paper's Table I
(``table1.md``, ``table1.json``, ``table1.csv``). ``reproduce ablations`` trains one algorithm (the paper's
RL+BC+CL) over the three ablations of the paper (down-sampling, networks, the Gaussian prior's sigma factor) and
writes ``ablations.md`` and ``ablations.json``.

One mechanism serves both: a ``Run`` (a ``TrainConfig`` and the ``EnvConfig`` it trains and is evaluated on) is
checked (``check_run``) without writing anything, trained or resumed (``train_run``; a complete run is not
retrained, an incomplete one is continued, a folder holding another config is refused), and the runs'
checkpoints are evaluated by ``evaluate_policies``, which caches every (policy, scenario) cell as JSON in
``DIR/eval/`` keyed by the checkpoint's weights and the evaluation settings, so that a rerun re-evaluates
nothing. Everything is written atomically (``io.atomic_write``). Each command first plans (``plan_table``,
``plan_ablations``): every argument is checked, and every run's config is compared with the one stored in its
folder, before anything is written. See docs/reproduce.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..checks import is_int, is_number, require
from ..env import EnvConfig
from ..env.dataset import dataset_noise, load_dataset
from ..env.scenarios import SCENARIOS
from ..env.uncertainty import NO_NOISE, NoiseConfig, noise_of
from ..io import atomic_write, config_dict, config_difference, jsonable
from ..policies import POLICIES, SHIPPED, shipped_net
from .collect import collect_dataset
from .evaluate import (DIGITS, FORMAT, HEADERS, METRICS, Evaluation, evaluate, noise_note, paired, paired_markdown,
                       read_json, to_markdown, trained_noise, write_csv, write_json)
from .figures import noise_figure

PAPER_SCENARIOS = ("init", "continuous", "edge")
"""The scenarios of the paper's tables, and of the expert dataset collected here."""
TABLES = ("downsample", "networks", "gaussian")
"""The ablation tables, in the paper's order."""
DOWNSAMPLE = (1, 2, 3, 4)
"""The down-sampling ablation: ``ObservationConfig.downsample_log2`` (the view is down-sampled by 2^N)."""
NETWORKS = (("resnet", "resnet"), ("resnet", "yolo"), ("yolo", "resnet"), ("yolo", "yolo"))
"""The network ablation: (policy_net, value_net)."""
LAMBDAS = (1.0, 2.0, 3.0, 4.0)
"""The Gaussian ablation: the prior's sigma factor ``lambda_sigma``."""
BC_STEPS = 2000
"""Default budget of bc and bc+cl: gradient steps."""
RL_STEPS = 4096
"""Default budget of every rl algo: env steps (at about 7 env steps/s for rl and 3.3 for +res on the Taichi
backend on 2 CPU cores, the seven rl algos of Table I train in about 1.7 hours together)."""
DATASET_SEED = 0
"""``collect_dataset``'s seed for the expert data collected here: scenario i, episode k has seed 1000 i + k."""
SEED_EVAL = 5000
"""Default first evaluation seed: disjoint from the collected dataset's seeds (below 3000)."""
EVAL_DIR, RUNS_DIR = "eval", "runs"
PRETRAIN_FOLDER = "bc_start"
"""Warm start: the folder (in ``runs/``) of the bc run the rl algos with bc start from."""
TABLE_FORMAT, ABLATIONS_FORMAT, FORMAT_VERSION = "agpnet-table", "agpnet-ablations", 1
ABLATION_METRICS = ("volume", "reward", "height", "done_rate")
"""The paper's ablation rows (volume left, total reward, mean height left), plus the done rate."""
ABLATION_HEADERS = {"volume": "volume left (m³) ↓", "reward": "total reward ↑", "height": "mean height left (m) ↓",
                    "done_rate": "done rate ↑", "time": "time (s) ↓"}
_FIXED_FIELDS = ("algo", "out", "total_steps", "dataset", "init")
"""TrainConfig fields ``reproduce`` sets itself (the others are ``options``)."""


def _check_int(value, name: str, lo: int, hi: int | None = None) -> int:
    if not (is_int(value) and value >= lo and (hi is None or value <= hi)):
        accepted = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
        raise ValueError(f"{name} must be {accepted}, got {value!r}")
    return int(value)


def _check_bool(value, name: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return value


def _check_names(values, known: Sequence[str], name: str) -> list[str]:
    names = [values] if isinstance(values, str) else list(values) if isinstance(values, Sequence) else None
    if not names or len(set(names)) != len(names) or any(n not in known for n in names):
        raise ValueError(f"{name} must be one or more distinct names from {tuple(known)}, got {values!r}")
    return names


def _check_out(out) -> Path:
    if not isinstance(out, (str, Path)) or not str(out):
        raise ValueError(f"out must be a folder path, got {out!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out must be a folder (or not exist yet), got the file {out}")
    return out


def _check_options(options) -> dict:
    # loads torch: imported on first use, the parsers import this module
    from ..policies.train import TrainConfig

    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict of TrainConfig fields or None, got {type(options).__name__}")
    known = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in _FIXED_FIELDS]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"options may hold the TrainConfig fields {known}, got unknown {unknown} (algo, out, "
                         f"total_steps, dataset and init are set by reproduce)")
    return dict(options)


def algo_label(name: str) -> str:
    """The paper's column label: ``"rl+bc+cl+res"`` -> ``"RL+BC+CL+res"``, ``"snp"`` -> ``"SnP"``."""
    if name == "snp":
        return "SnP"
    return "+".join(p if p == "res" else p.upper() for p in name.split("+"))


def folder_name(algo: str) -> str:
    """An algo as a folder name: ``+`` replaced by ``_``."""
    return algo.replace("+", "_")


# --------------------------------------------------------------------------------------------------------------
# Environments and expert data


def env_config(max_actions: int | None = None, downsample_log2: int | None = None):
    """``EnvConfig()`` with the observation's ``downsample_log2`` and ``max_actions`` replaced where given (what
    ``agpnet train`` trains rl on, and what the expert data is collected under). A value the config refuses
    raises its ValueError."""
    config = EnvConfig()
    if downsample_log2 is not None:
        config = dataclasses.replace(config, observation=dataclasses.replace(config.observation,
                                                                             downsample_log2=downsample_log2))
    if max_actions is not None:
        config = dataclasses.replace(config, max_actions=max_actions)
    return config


@dataclass(frozen=True)
class ExpertData:
    """An expert dataset a run trains on: ``path``, the ``EnvConfig`` it must hold, and whether ``ensure``
    collects it (``episodes`` episodes per paper scenario of ``actor``, labelled by ``label`` where given, seed
    ``seed``, under ``noise``) when it is absent."""

    path: Path
    config: object
    episodes: int | None = None
    """Episodes per scenario to collect; None: a given file, never collected."""
    own_max_actions: bool = False
    """A given file whose ``max_actions`` the runs replace (``TrainConfig.max_actions`` set): not compared."""
    actor: str = "snp"
    """The policy that drives the collected episodes."""
    label: str | None = None
    """The policy whose actions are recorded on the actor's states (DAgger), or None: the actor's own."""
    seed: int = DATASET_SEED
    noise: NoiseConfig = NO_NOISE
    """The noise the collected episodes run under."""

    @property
    def policy(self) -> str:
        """The dataset's policy name as ``collect_dataset`` writes it."""
        return self.actor if self.label is None else f"{self.actor}>{self.label}"

    def seeds(self) -> dict[str, set[int]]:
        """The reset seeds of the dataset's episodes, per scenario (known before it is collected)."""
        if self.path.is_file():
            data = load_dataset(self.path)
            out: dict[str, set[int]] = {}
            for seed, scenario in zip(data.episode_seed, data.episode_scenario):
                out.setdefault(data.scenarios[int(scenario)], set()).add(int(seed))
            return out
        return {s: set(range(self.seed + 1000 * i, self.seed + 1000 * i + self.episodes))
                for i, s in enumerate(PAPER_SCENARIOS)}

    def check(self) -> None:
        """Refuse a file that exists but was collected under another config or (for a collected one) with other
        settings; writes nothing."""
        if self.path.exists() and not self.path.is_file():
            raise ValueError(f"dataset {self.path} must be a file, got a folder")
        if not self.path.is_file():
            if self.episodes is None:
                raise ValueError(f"dataset {self.path}: no such file")
            return
        data = load_dataset(self.path)
        stored = dict(data.config_dict)
        want = config_dict(self.config)
        if self.own_max_actions:  # train replaces the file's max_actions by TrainConfig.max_actions
            stored["max_actions"] = want["max_actions"]
        diff = config_difference(stored, want)
        if diff:
            raise ValueError(f"dataset {self.path} ran under another EnvConfig than the runs train and are evaluated "
                             f"on ({diff}); collect it with the same settings (e.g. --max-actions)")
        if self.episodes is not None:
            collect = data.user_meta.get("collect", {})
            got = (data.policy, data.scenarios, collect.get("seed"), collect.get("episodes_per_scenario"))
            want_meta = (self.policy, list(PAPER_SCENARIOS), self.seed, self.episodes)
            if got != want_meta:
                raise ValueError(f"dataset {self.path} exists but was collected with (policy, scenarios, seed, "
                                 f"episodes per scenario) = {got}, not {want_meta}; delete it to collect it anew, or "
                                 f"pass the dataset episodes it was collected with")
            if self.label is not None and collect.get("label_view") != "true":
                raise ValueError(f"dataset {self.path} exists but its labels were chosen from the observations, not "
                                 f"from the true state (written before labels saw it); delete it to collect it anew")
            if dataset_noise(data) != self.noise:
                raise ValueError(f"dataset {self.path} exists but was collected under {dataset_noise(data).describe()}"
                                 f", not {self.noise.describe()} (--pose-noise, --height-noise); delete it to collect "
                                 f"it anew, or pass the noise it was collected under")

    def ensure(self, backend: str, storage: str, arch: str, progress: bool = False) -> Path:
        """The dataset's path, collecting it first if it is absent (``collect_dataset``, atomic)."""
        if not self.path.is_file():
            collect_dataset(self.actor, list(PAPER_SCENARIOS), self.episodes, seed=self.seed, config=self.config,
                            backend=backend, storage=storage, arch=arch, out=self.path, progress=progress,
                            label=self.label, noise=self.noise)
        return self.path


def _check_disjoint(data: ExpertData, scenarios: Sequence[str], episodes: int, seed_eval: int) -> None:
    """Refuse evaluation episodes that are also expert episodes (same scenario, same reset seed)."""
    evaluated = set(range(seed_eval, seed_eval + episodes))
    for scenario, seeds in data.seeds().items():
        common = sorted(evaluated & seeds) if scenario in scenarios else []
        if common:
            raise ValueError(f"seed_eval: the evaluation episodes (seeds {seed_eval} .. {seed_eval + episodes - 1}) "
                             f"include {len(common)} of the expert dataset {data.path}'s {scenario} episodes (e.g. "
                             f"seed {common[0]}); choose seed_eval outside its seeds (e.g. >= 3000)")


# --------------------------------------------------------------------------------------------------------------
# Runs: check, train or resume


@dataclass(frozen=True)
class Run:
    """One training run: ``config`` (``out`` is its folder) and the ``EnvConfig`` it trains and is evaluated
    on; ``data``, for the algos with bc, the expert dataset (``config.dataset``)."""

    name: str
    config: object
    env_config: object
    data: ExpertData | None = None
    pretrain: Run | None = None
    """The bc run whose checkpoint starts this one (``config.init``; ``warm_start``), trained first."""

    @property
    def checkpoint(self) -> Path:
        # loads torch: imported on first use, the parsers import this module
        from ..policies.train import CHECKPOINT_FILE

        return Path(self.config.out) / CHECKPOINT_FILE


def make_run(name: str, algo: str, folder, env, data: ExpertData | None, bc_steps: int, rl_steps: int,
             options: dict, pretrain_folder=None, warm_lr: float | None = None) -> Run:
    """The run of ``algo`` in ``folder``: ``bc_steps`` gradient steps (bc, bc+cl) or ``rl_steps`` env steps
    (rl*), on ``data`` for the algos with bc, every other TrainConfig field from ``options``. With
    ``pretrain_folder`` (warm start), an rl algo with bc starts from the checkpoint of a bc run in that folder
    (``bc_steps`` on the same data, the same policy net, group norm as rl needs), which ``train_run`` trains
    first, and fine-tunes it at learning rate ``warm_lr`` (None: ``options``' or rl's default); the other algos
    ignore both."""
    # loads torch: imported on first use, the parsers import this module
    from ..policies.train import TrainConfig, is_rl, parts

    bc = "bc" in parts(algo)
    if not is_rl(algo):  # bc steps no env: its noise is its dataset's (ExpertData.noise)
        options = {k: v for k, v in options.items() if k != "noise"}
    config = TrainConfig(algo=algo, out=str(folder), total_steps=rl_steps if is_rl(algo) else bc_steps,
                         dataset=str(data.path) if bc else None, **options)
    pretrain = None
    if pretrain_folder is not None and bc and is_rl(algo):
        # bc has no value net: its default keeps one pretrain run for every value_net
        opts = {**options, "norm": "group", "value_net": TrainConfig.value_net}
        pretrain = make_run(f"{name} (bc start)", "bc", pretrain_folder, env, data, bc_steps, rl_steps, opts)
        config = dataclasses.replace(config, init=str(pretrain.checkpoint),
                                     lr=config.lr if warm_lr is None else warm_lr)
    return Run(name, config, env, data if bc else None, pretrain)


def _probe(config, probe_out: str):
    """The checks of ``check_config`` that need no dataset: ``config`` as the rl algo without bc of the same
    parts (``rl`` or ``rl+cl``), without a dataset, in ``probe_out`` (a folder that is never created)."""
    # loads torch: imported on first use, the parsers import this module
    from ..policies.train import is_rl, parts

    rl = is_rl(config.algo)
    changes = {"algo": "rl+cl" if "cl" in parts(config.algo) else "rl", "dataset": None, "out": probe_out}
    if not rl:  # bc: its steps are gradient steps, its norm may be batch; the PPO fields are not its own
        batch = config.num_envs * config.num_steps if is_int(config.num_envs) and is_int(config.num_steps) else 1
        changes.update(total_steps=max(1, batch), num_minibatches=1, norm=None)
    return dataclasses.replace(config, **changes)


def check_run(run: Run, probe_out) -> None:
    """Check ``run`` before anything is written: its settings (``check_config``, on the dataset where it exists,
    else on a probe without it), and, where its folder already holds a run, that the stored config is the one
    it would write (refused otherwise, naming the folder and the first differing field)."""
    # loads torch: imported on first use, the parsers import this module
    from ..policies.train import CONFIG_FILE, check_config, check_noise, full_config, stored_config

    config, out = run.config, Path(run.config.out)
    check_noise(config)  # the probe below drops an algo's other parts, +res among them
    if out.exists() and not out.is_dir():
        raise ValueError(f"run folder {out} must be a folder, got a file")
    checked = config
    if run.pretrain is not None:
        check_run(run.pretrain, probe_out)
        if not run.pretrain.checkpoint.is_file():  # trained first; make_run builds its net as this run's
            checked = dataclasses.replace(config, init=None)
    if run.data is not None and run.data.path.is_file():
        check_config(dataclasses.replace(checked, out=str(probe_out)))
    else:
        check_config(_probe(checked, str(probe_out)))
    stored = out / CONFIG_FILE
    if stored.is_file():
        full = full_config(config, run.env_config)
        try:
            diff = config_difference(stored_config(json.loads(stored.read_text())), full)
        except json.JSONDecodeError as err:
            diff = f"{CONFIG_FILE} is not JSON ({err})"
        if diff:
            raise ValueError(f"run folder {out} holds a run with another config ({diff}); delete the folder to "
                             f"train it anew, or choose another out folder")


def train_run(run: Run, progress: bool = False) -> Path:
    """Train ``run`` or, where its folder holds it already, continue it (``train(..., resume=True)``; a complete
    run is not retrained, nothing is written); returns the checkpoint's path. A folder whose run was stopped
    before its first checkpoint (``config.json`` but no training state) is trained from the start."""
    # loads torch: imported on first use, the parsers import this module
    from ..policies.train import CONFIG_FILE, STATE_FILE, check_config, train

    out = Path(run.config.out)
    if run.pretrain is not None:
        train_run(run.pretrain, progress)
    check_run(run, out / ".reproduce-check")
    stored, state = out / CONFIG_FILE, out / STATE_FILE
    if stored.is_file() and not state.is_file():
        stored.unlink()  # its config matched (check_run) but no update was saved: start over
    resume = stored.is_file()
    prepared = check_config(run.config, resume)
    diff = config_difference(config_dict(prepared.env_config), config_dict(run.env_config))
    if diff:
        raise ValueError(f"run {out} would train on another EnvConfig than it is evaluated on ({diff})")
    summary = train(run.config, resume=resume, progress=progress, prepared=prepared)
    if not summary["complete"]:
        raise RuntimeError(f"run {out} ended at update {summary['update']} of {summary['total_updates']}")
    return run.checkpoint


# --------------------------------------------------------------------------------------------------------------
# Evaluation with a cache


@dataclass(frozen=True)
class Entry:
    """A policy to evaluate: its table ``name``, ``policy`` (a ``POLICIES`` name or a checkpoint path) and the
    ``EnvConfig`` it runs under."""

    name: str
    policy: str
    env_config: object
    noise: NoiseConfig | None = None
    """The noise it is evaluated under; None: the evaluation's (``evaluate_policies``' ``noise``)."""


def _normal(value):
    return json.loads(json.dumps(value))


def evaluate_policies(entries: Sequence[Entry], scenarios: Sequence[str], episodes: int, seed: int,
                      backend: str = "taichi", storage: str = "ndarray", arch: str = "auto", cache_dir=None,
                      progress: bool = False, noise=None, cluster=None):
    """An ``evaluate.Evaluation`` (no meta) of every entry on every scenario (``episodes`` episodes, seeds ``seed +
    k``): ``table[name][scenario][metric] = {"mean", "std"}`` and, where known, the per-episode ``values``. With
    ``cache_dir``, each (entry, scenario) cell is read from ``cache_dir/NAME_SCENARIO.json`` where that file was
    written for the same weights (the checkpoint's SHA-256) and settings, and written there (atomically)
    otherwise. ``noise`` (a ``NoiseConfig``; None: none) is the noise of the entries that name none; a noise is
    part of the cache key only where it is active, so the cells of clean evaluations cached before stay valid.
    ``cluster`` (a ``distributed.Cluster``; None: this process) runs each cell's episodes in shards on Ray, with
    the same results."""
    noise = noise_of(noise)
    out, values = {}, {}
    for entry in entries:
        entry_noise = noise if entry.noise is None else noise_of(entry.noise)
        if entry.policy in POLICIES:
            source = entry.policy
        elif entry.policy in SHIPPED:  # its observation is checked by make_policy, as evaluate runs it
            # loads torch: imported on first use, not for the rule-based policies
            from ..policies.checkpoint import load_checkpoint

            source = load_checkpoint(SHIPPED[entry.policy])[1]["sha256"]
        else:
            # loads torch: imported on first use, not for the rule-based policies
            from ..policies.checkpoint import load_checkpoint

            source = load_checkpoint(entry.policy, entry.env_config)[1]["sha256"]  # refuses another config
        out[entry.name], values[entry.name] = {}, {}
        for scenario in scenarios:
            key = _normal({"source": source, "scenario": scenario, "episodes": int(episodes), "seed": int(seed),
                           "backend": backend, "storage": storage, "arch": arch,
                           "config": config_dict(entry.env_config),
                           **({"noise": entry_noise.to_dict()} if entry_noise.active else {})})
            path = None if cache_dir is None else Path(cache_dir) / f"{folder_name(entry.name)}_{scenario}.json"
            if path is not None and path.is_file():
                try:
                    cached = read_json(path)
                except (ValueError, OSError):
                    cached = None
                if cached is not None and cached.meta.get("cache") == key and entry.name in cached.table:
                    out[entry.name][scenario] = cached.table[entry.name][scenario]
                    if scenario in cached.values.get(entry.name, {}):
                        values[entry.name][scenario] = cached.values[entry.name][scenario]
                    continue
            ev = evaluate([entry.policy], [scenario], episodes, seed=seed, config=entry.env_config, backend=backend,
                          storage=storage, arch=arch, progress=progress, noise=entry_noise,
                          ray=None if cluster is None else cluster.address,
                          workers=None if cluster is None else cluster.workers)
            stats, per_episode = ev.table[entry.policy][scenario], ev.values[entry.policy][scenario]
            out[entry.name][scenario], values[entry.name][scenario] = stats, per_episode
            if path is not None:
                meta = {**ev.meta, "policies": [entry.name], "source": entry.policy, "cache": key}
                if "trained_noise" in meta:  # keyed by the entry's name, as the table is
                    meta["trained_noise"] = {entry.name: meta["trained_noise"][entry.policy]}
                write_json(Evaluation({entry.name: {scenario: stats}}, meta,
                                      values={entry.name: {scenario: per_episode}}), path)
    return Evaluation(out, {}, values={name: v for name, v in values.items() if v})


# --------------------------------------------------------------------------------------------------------------
# Table I


@dataclass(frozen=True)
class EvalSettings:
    """How a reproduce command evaluates: ``episodes`` episodes per scenario of ``scenarios``, episode k reset
    with ``seed_eval`` + k, on the simulator ``backend``/``storage``/``arch``."""

    scenarios: list[str]
    episodes: int
    seed_eval: int
    backend: str
    storage: str
    arch: str
    noise: NoiseConfig = NO_NOISE
    """The noise every entry that names none is evaluated under."""

    def evaluate(self, entries: Sequence[Entry], cache_dir, progress: bool = False, cluster=None):
        return evaluate_policies(entries, self.scenarios, self.episodes, self.seed_eval, self.backend, self.storage,
                                 self.arch, cache_dir=cache_dir, progress=progress, noise=self.noise,
                                 cluster=cluster)

    def train(self, runs: Sequence[Run], datasets: Sequence[ExpertData], progress: bool = False,
              cluster=None) -> dict[str, Path]:
        """Each run's checkpoint by name, once ``datasets`` are collected (where absent) and ``runs`` trained or
        resumed (``train_run``): here, one after the other, or as Ray tasks on ``cluster``
        (``distributed.Cluster.train``)."""
        if cluster is not None:
            return cluster.train(runs, datasets, self.backend, self.storage, self.arch, progress)
        for data in datasets:
            data.ensure(self.backend, self.storage, self.arch, progress)
        return {run.name: train_run(run, progress) for run in runs}

    def meta(self) -> dict:
        """The settings under the keys of ``evaluate``'s meta (``noise`` only where there is some)."""
        return {"seed": self.seed_eval, "episodes": self.episodes, "scenarios": list(self.scenarios),
                "backend": self.backend, "storage": self.storage,
                **({"noise": self.noise.to_dict()} if self.noise.active else {})}


@dataclass
class TablePlan:
    """What ``run_table`` does: checked by ``plan_table``, nothing written yet."""

    out: Path
    runs: list[Run]
    data: ExpertData | None
    env_config: object
    eval: EvalSettings
    warm_start: bool = False
    """Whether a run starts from a bc run (``Run.pretrain``)."""


@dataclass
class Report:
    """What a reproduce command produced: ``data`` (Table I: an ``evaluate.Evaluation``; the ablations: their
    JSON object), ``markdown`` (the paper-layout tables) and the ``paths`` written."""

    data: object
    markdown: str
    paths: list[Path] = field(default_factory=list)


def _sim_settings(options: dict) -> tuple[str, str, str]:
    # loads torch: imported on first use, the parsers import this module
    from ..policies.train import TrainConfig

    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    return tuple(options.get(k, defaults[k]) for k in ("backend", "storage", "arch"))  # type: ignore[return-value]


def _check_common(out, scenarios, episodes, seed_eval, dataset_episodes, bc_steps, rl_steps, options):
    out = _check_out(out)
    scenarios = _check_names(scenarios, SCENARIOS, "scenarios")
    episodes = _check_int(episodes, "episodes", 1)
    seed_eval = _check_int(seed_eval, "seed_eval", 0, 2**62)
    dataset_episodes = _check_int(dataset_episodes, "dataset_episodes", 1, 1000)
    bc_steps = _check_int(bc_steps, "bc_steps", 1)
    rl_steps = _check_int(rl_steps, "rl_steps", 1)
    options = _check_options(options)
    return out, scenarios, episodes, seed_eval, dataset_episodes, bc_steps, rl_steps, options


def _check_warm(warm_start, warm_lr) -> tuple[bool, float | None]:
    warm_start = _check_bool(warm_start, "warm_start")
    if warm_lr is not None:
        require(is_number(warm_lr) and warm_lr > 0, "warm_lr", "None or a finite number > 0", warm_lr)
        if not warm_start:
            raise ValueError("warm_lr is the learning rate of the runs that start from the bc run: it needs "
                             "warm_start=True")
        warm_lr = float(warm_lr)
    return warm_start, warm_lr


def _with_noise(options: dict, noise) -> tuple[dict, NoiseConfig]:
    """``options`` with the rl runs' noise, and the noise checked: the one noise of a reproduce command (its runs',
    its collected expert data's and its evaluation's) comes as ``noise``, not among the options."""
    noise = noise_of(noise)
    if "noise" in options:
        raise ValueError("options must not hold noise: pass it as noise= (the runs', the expert data's and the "
                         "evaluation's at once)")
    return ({**options, "noise": noise} if noise.active else options), noise


def plan_table(out, algos=None, scenarios=PAPER_SCENARIOS, episodes: int = 50, seed_eval: int = SEED_EVAL,
               dataset=None, dataset_episodes: int = 150, bc_steps: int = BC_STEPS, rl_steps: int = RL_STEPS,
               options: dict | None = None, warm_start: bool = False, noise=None,
               warm_lr: float | None = None) -> TablePlan:
    """Check everything ``reproduce_table`` takes, and every run folder already there, before anything is
    written. ``algos``: names from ``ALGOS`` (None: all); ``dataset``: an ``agpnet collect`` file (None:
    ``out/snp_dataset.npz``, collected when absent with ``dataset_episodes`` SnP episodes per paper scenario);
    ``options``: the other TrainConfig fields (backend, storage, arch, seed, num_envs, ...); ``warm_start``:
    the rl algos with bc start from one bc run (``runs/bc_start``, ``make_run``) instead of from scratch, and
    fine-tune it at learning rate ``warm_lr`` (None: rl's default; needs ``warm_start``).
    ``noise`` (a ``NoiseConfig``; None: none): the rl runs train under it, the expert data collected here is
    collected under it (a given ``dataset`` is taken as it is), and every policy is evaluated under it."""
    # loads torch: imported on first use, the parsers import this module
    from ..policies.train import ALGOS, parts

    out, scenarios, episodes, seed_eval, dataset_episodes, bc_steps, rl_steps, options = _check_common(
        out, scenarios, episodes, seed_eval, dataset_episodes, bc_steps, rl_steps, options)
    options, noise = _with_noise(options, noise)
    warm_start, warm_lr = _check_warm(warm_start, warm_lr)
    algos = [a for a in ALGOS if a in _check_names(list(ALGOS) if algos is None else algos, ALGOS, "algos")]
    if dataset is not None and not isinstance(dataset, (str, Path)):
        raise ValueError(f"dataset must be None or the path of an agpnet collect file, got {dataset!r}")
    env = env_config(options.get("max_actions"))
    data = None
    if any("bc" in parts(a) for a in algos):
        data = (ExpertData(Path(dataset), env, own_max_actions=options.get("max_actions") is not None)
                if dataset is not None
                else ExpertData(out / "snp_dataset.npz", env, dataset_episodes, noise=noise))
        data.check()
        _check_disjoint(data, scenarios, episodes, seed_eval)
    pretrain = out / RUNS_DIR / PRETRAIN_FOLDER if warm_start else None
    runs = [make_run(a, a, out / RUNS_DIR / folder_name(a), env, data, bc_steps, rl_steps, options, pretrain,
                     warm_lr) for a in algos]
    probe = out / RUNS_DIR / ".reproduce-check"
    for run in runs:
        check_run(run, probe)
    return TablePlan(out, runs, data, env, EvalSettings(scenarios, episodes, seed_eval, *_sim_settings(options),
                                                        noise), any(r.pretrain is not None for r in runs))


def paper_table(evaluation, labels: dict[str, str] | None = None) -> str:
    """Table I in the paper's layout: one column per policy, rows grouped by scenario, each metric (and the
    done rate) as mean ± std. ``labels``: column headers by policy name (default ``algo_label``)."""
    arrows = {"volume": " ↓", "height": " ↓", "time": " ↓", "reward": " ↑", "done_rate": " ↑"}
    names = list(evaluation.table)
    labels = labels or {}
    lines = ["| scenario | metric | " + " | ".join(labels.get(n, algo_label(n)) for n in names) + " |",
             "|---|---|" + "|".join(["---:"] * len(names)) + "|"]
    for scenario in evaluation.meta["scenarios"]:
        for k, metric in enumerate(METRICS):
            cells = [f"**{scenario}**" if k == 0 else "", HEADERS[metric] + arrows[metric]]
            for name in names:
                s = evaluation.table[name][scenario][metric]
                cells.append(f"{s['mean']:.{DIGITS[metric]}f} ± {s['std']:.{DIGITS[metric]}f}")
            lines.append("| " + " | ".join(cells) + " |")
    meta = evaluation.meta
    last = meta["seed"] + meta["episodes"] - 1
    lines += ["", (f"{meta['episodes']} episodes per cell, seeds {meta['seed']} .. {last}, {meta['backend']} "
                   f"backend; mean ± std over the episodes (ddof = 0).{noise_note(meta)}")]
    return "\n".join(lines)


def run_table(plan: TablePlan, progress: bool = False, cluster=None) -> Report:
    """Collect the expert data (if absent), train or resume every run, evaluate SnP and every checkpoint, write
    ``table1.md``, ``table1.json`` and ``table1.csv`` in ``plan.out``; on Ray with ``cluster`` (a
    ``distributed.Cluster``)."""
    ev = plan.eval
    checkpoints = ev.train(plan.runs, [plan.data] if plan.data is not None else [], progress, cluster)
    entries = [Entry("snp", "snp", plan.env_config)] + [Entry(r.name, str(checkpoints[r.name]), r.env_config)
                                                        for r in plan.runs]
    result = ev.evaluate(entries, plan.out / EVAL_DIR, progress, cluster)
    table = result.table
    meta = {**ev.meta(), "policies": list(table), "config": config_dict(plan.env_config), "version": __version__, "format": FORMAT,
            "checkpoints": {name: str(path) for name, path in checkpoints.items()},
            "train": {r.name: dataclasses.asdict(r.config) for r in plan.runs}, "warm_start": plan.warm_start,
            "dataset": None if plan.data is None else str(plan.data.path)}
    evaluation = Evaluation(table, meta, values=result.values)
    paper = paper_table(evaluation)
    warm = [r.config.lr for r in plan.runs if r.pretrain is not None]
    start = ""
    if warm:
        rate = "rl's default learning rate" if warm[0] is None else f"learning rate {warm[0]:g}"
        start = f"The rl algos with bc started from the bc run `runs/bc_start` (warm start), fine-tuned at {rate}." \
                "\n\n"
    text = (f"# Table I (reproduced)\n\n{start}{paper}\n\n## Long form\n\n{to_markdown(evaluation)}\n\n"
            f"Checkpoints: {', '.join(f'{n}: `{p}`' for n, p in checkpoints.items()) or 'none'}.\n")
    paths = [write_json(evaluation, plan.out / "table1.json"), write_csv(evaluation, plan.out / "table1.csv"),
             atomic_write(plan.out / "table1.md", lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))]
    return Report(evaluation, paper, paths)


def reproduce_table(out, algos=None, scenarios=PAPER_SCENARIOS, episodes: int = 50, seed_eval: int = SEED_EVAL,
                    dataset=None, dataset_episodes: int = 150, bc_steps: int = BC_STEPS, rl_steps: int = RL_STEPS,
                    options: dict | None = None, progress: bool = False, warm_start: bool = False,
                    noise=None, cluster=None, warm_lr: float | None = None) -> Report:
    """``run_table(plan_table(...))``: the paper's Table I end to end, into the folder ``out``."""
    return run_table(plan_table(out, algos, scenarios, episodes, seed_eval, dataset, dataset_episodes, bc_steps,
                                rl_steps, options, warm_start, noise, warm_lr), progress, cluster)


# --------------------------------------------------------------------------------------------------------------
# Ablations


@dataclass
class Cell:
    """One column of an ablation table: its ``label``, ``value``, and the ``run`` (None: not run, ``reason``)."""

    table: str
    label: str
    value: object
    run: Run | None
    reason: str | None = None
    state_size: tuple[int, int] | None = None
    policy_params: int | None = None


@dataclass
class AblationPlan:
    """What ``run_ablations`` does: checked by ``plan_ablations``, nothing written yet."""

    out: Path
    algo: str
    cells: list[Cell]
    data: list[ExpertData]
    eval: EvalSettings
    warm_start: bool = False
    """Whether a run starts from a bc run (``Run.pretrain``)."""


def _policy_params(env, options: dict, algo: str) -> int:
    # torch: imported on first use, the parsers import this module
    import torch

    from ..policies.networks import PolicyNet, parameter_count
    from ..policies.train import TrainConfig

    probe = TrainConfig(algo=algo, out="", total_steps=1, **options)
    with torch.random.fork_rng(devices=[]):
        net = PolicyNet.for_config(env, probe.policy_net, probe.lambda_sigma, norm=probe.norm_used)
    return parameter_count(net)


def plan_ablations(out, algo: str = "rl+bc+cl", tables=TABLES, downsample=DOWNSAMPLE, networks=NETWORKS,
                   lambdas=LAMBDAS, scenarios=PAPER_SCENARIOS, episodes: int = 20, seed_eval: int = SEED_EVAL,
                   dataset_episodes: int = 50, bc_steps: int = BC_STEPS, rl_steps: int = RL_STEPS,
                   options: dict | None = None, warm_start: bool = False, noise=None,
                   warm_lr: float | None = None) -> AblationPlan:
    """Check everything ``reproduce_ablations`` takes before anything is written. ``tables``: names from
    ``TABLES``; ``downsample``, ``networks``, ``lambdas``: the values of each table (the paper's by default);
    the fields a table does not vary come from ``options`` (policy_net, value_net, lambda_sigma) or
    ``EnvConfig()`` (downsample_log2). A down-sampling value the EnvConfig refuses is a cell not run, with the
    reason. Runs whose TrainConfig is the same (the default cell of several tables) are one run. ``warm_start``:
    an rl algo with bc starts each cell from a bc run of that cell's data and policy net (``make_run``), at
    learning rate ``warm_lr``.
    ``noise``: as ``plan_table``'s (the runs, the expert data and the evaluation under it)."""
    # loads torch: imported on first use, the parsers import this module
    from ..policies.networks import VARIANTS, check_lambda_sigma
    from ..policies.train import ALGOS, TrainConfig, parts

    out, scenarios, episodes, seed_eval, dataset_episodes, bc_steps, rl_steps, options = _check_common(
        out, scenarios, episodes, seed_eval, dataset_episodes, bc_steps, rl_steps, options)
    options, noise = _with_noise(options, noise)
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
    warm_start, warm_lr = _check_warm(warm_start, warm_lr)
    tables = [t for t in TABLES if t in _check_names(tables, TABLES, "tables")]
    values = {"downsample": list(downsample) if isinstance(downsample, Sequence) else downsample,
              "networks": list(networks) if isinstance(networks, Sequence) else networks,
              "lambdas": list(lambdas) if isinstance(lambdas, Sequence) else lambdas}
    for name, vals in values.items():
        if not isinstance(vals, list) or not vals or len({repr(v) for v in vals}) != len(vals):
            raise ValueError(f"{name} must be a non-empty list of distinct values, got {vals!r}")
    for n in values["downsample"]:
        if not is_int(n):
            raise ValueError(f"downsample values must be integers (downsample_log2), got {n!r}")
    for pair in values["networks"]:
        if not (isinstance(pair, (tuple, list)) and len(pair) == 2 and all(p in VARIANTS for p in pair)):
            raise ValueError(f"networks must be (policy_net, value_net) pairs of {VARIANTS}, got {pair!r}")
    for lam in values["lambdas"]:
        check_lambda_sigma(lam)
    bc = "bc" in parts(algo)
    default_n = EnvConfig().observation.downsample_log2
    max_actions = options.get("max_actions")
    datasets: dict[int, ExpertData] = {}
    runs: dict[str, Run] = {}

    def cell(table: str, label: str, value, n: int, overrides: dict) -> Cell:
        try:
            env = env_config(max_actions, n)
        except ValueError as err:
            return Cell(table, label, value, None, f"invalid EnvConfig: {err}")
        size, opts = env.observation.pixel_grid, {**options, **overrides}
        if not bc and n != default_n:
            return Cell(table, label, value, None, f"{algo} trains without expert data, on EnvConfig() (only "
                        "max_actions can be set): its observation cannot be changed", size,
                        _policy_params(env, opts, algo))
        data = None
        if bc:
            data = datasets.setdefault(n, ExpertData(out / f"snp_dataset_ds{n}.npz", env, dataset_episodes,
                                                     noise=noise))
        net, value, lam = (opts.get(f, getattr(TrainConfig, f)) for f in ("policy_net", "value_net", "lambda_sigma"))
        folder = f"{folder_name(algo)}-ds{n}-P{net}-V{value}-lambda{float(lam):g}"
        pretrain = out / RUNS_DIR / f"{PRETRAIN_FOLDER}-ds{n}-P{net}-lambda{float(lam):g}" if warm_start else None
        run = make_run(folder, algo, out / RUNS_DIR / folder, env, data, bc_steps, rl_steps, opts, pretrain,
                       warm_lr)
        if folder in runs and runs[folder] != run:  # cannot happen: the folder names the fields that vary
            raise AssertionError(f"two ablation cells map to {folder} with other configs")
        run = runs.setdefault(folder, run)
        return Cell(table, label, value, run, None, size, _policy_params(env, opts, algo))

    cells: list[Cell] = []
    if "downsample" in tables:
        cells += [cell("downsample", f"2^{n}", int(n), int(n), {}) for n in values["downsample"]]
    if "networks" in tables:
        short = {"resnet": "r", "yolo": "Y"}
        cells += [cell("networks", f"P={short[p]}, V={short[v]}", [p, v], default_n,
                       {"policy_net": p, "value_net": v}) for p, v in values["networks"]]
    if "gaussian" in tables:
        cells += [cell("gaussian", f"{float(lam):g}", float(lam), default_n, {"lambda_sigma": float(lam)})
                  for lam in values["lambdas"]]
    for data in datasets.values():
        data.check()
        _check_disjoint(data, scenarios, episodes, seed_eval)
    probe = out / RUNS_DIR / ".reproduce-check"
    for run in runs.values():
        check_run(run, probe)
    return AblationPlan(out, algo, cells, list(datasets.values()),
                        EvalSettings(scenarios, episodes, seed_eval, *_sim_settings(options), noise),
                        any(r.pretrain is not None for r in runs.values()))


def pooled(per_scenario: dict[str, dict[str, float]]) -> dict[str, float]:
    """The mean and population std over the episodes of several scenarios of equal episode counts, from each
    scenario's mean and std (ddof = 0)."""
    means = np.array([s["mean"] for s in per_scenario.values()], np.float64)
    stds = np.array([s["std"] for s in per_scenario.values()], np.float64)
    mean = float(means.mean())
    var = float(np.mean(stds ** 2 + means ** 2) - mean ** 2)
    return {"mean": mean, "std": math.sqrt(max(var, 0.0))}


def _ablation_markdown(report: dict) -> str:
    titles = {"downsample": "State-space down-sampling", "networks": "Network architectures (P: policy, V: value; "
              "r: ResNet, Y: YOLO-lite)", "gaussian": "Gaussian prior's sigma factor"}
    scenarios = report["meta"]["scenarios"]
    scopes = (["all"] if len(scenarios) > 1 else []) + list(scenarios)
    parts = [f"# Ablations of {algo_label(report['meta']['algo'])} (reproduced)"]
    for table, cells in report["tables"].items():
        lines = [f"## {titles[table]}", "", "| | " + " | ".join(c["label"] for c in cells) + " |",
                 "|---|" + "|".join(["---:"] * len(cells)) + "|"]
        if table == "downsample":
            lines.append("| state space size (pixels) | " + " | ".join(
                f"{c['state_size'][0]}x{c['state_size'][1]}" if c.get("state_size") else "–" for c in cells) + " |")
            lines.append("| params in policy net | " + " | ".join(
                f"{c['policy_params']:,}" if c.get("policy_params") is not None else "–" for c in cells) + " |")
        for scope in scopes:
            for metric in ABLATION_METRICS:
                row = [f"{ABLATION_HEADERS[metric]}, {scope}"]
                for c in cells:
                    if c["status"] != "ok":
                        row.append("not run")
                        continue
                    s = c["results"][scope][metric]
                    row.append(f"{s['mean']:.{DIGITS[metric]}f} ± {s['std']:.{DIGITS[metric]}f}")
                lines.append("| " + " | ".join(row) + " |")
        notes = [f"- {c['label']}: not run: {c['reason']}" for c in cells if c["status"] != "ok"]
        parts.append("\n".join(lines + ([""] + notes if notes else [])))
    meta = report["meta"]
    parts.append(f"{meta['episodes']} episodes per scenario and cell, seeds {meta['seed']} .. "
                 f"{meta['seed'] + meta['episodes'] - 1}, scenarios {', '.join(scenarios)}, {meta['backend']} "
                 f"backend; mean ± std over the episodes (ddof = 0)"
                 + ("; 'all' pools the scenarios' episodes" if len(scenarios) > 1 else "")
                 + ("; every run started from a bc run of its cell's data and policy net (warm start)."
                    if meta.get("warm_start") else ".") + noise_note(meta))
    return "\n\n".join(parts) + "\n"


def run_ablations(plan: AblationPlan, progress: bool = False, cluster=None) -> Report:
    """Collect the expert data needed (if absent), train or resume every run, evaluate them, write
    ``ablations.md`` and ``ablations.json`` in ``plan.out``; on Ray with ``cluster`` (a ``distributed.Cluster``)."""
    ev = plan.eval
    runs = list(dict.fromkeys(c.run.name for c in plan.cells if c.run is not None))
    by_name = {c.run.name: c.run for c in plan.cells if c.run is not None}
    checkpoints = ev.train([by_name[n] for n in runs], plan.data, progress, cluster)
    results = ev.evaluate([Entry(n, str(checkpoints[n]), by_name[n].env_config) for n in runs], plan.out / EVAL_DIR,
                          progress, cluster).table
    tables: dict = {}
    for c in plan.cells:
        entry = {"label": c.label, "value": c.value, "status": "ok" if c.run is not None else "not run",
                 "reason": c.reason, "state_size": list(c.state_size) if c.state_size else None,
                 "policy_params": c.policy_params, "run": None, "results": None}
        if c.run is not None:
            per = results[c.run.name]
            res = {s: per[s] for s in ev.scenarios}
            if len(ev.scenarios) > 1:
                res = {"all": {m: pooled({s: per[s][m] for s in ev.scenarios}) for m in per[ev.scenarios[0]]},
                       **res}
            entry.update(run=str(c.run.config.out), checkpoint=str(checkpoints[c.run.name]), results=res)
        tables.setdefault(c.table, []).append(entry)
    report = {"format": ABLATIONS_FORMAT, "format_version": FORMAT_VERSION, "tables": tables,
              "meta": {"algo": plan.algo, **ev.meta(), "version": __version__, "warm_start": plan.warm_start,
                       "train": {n: dataclasses.asdict(by_name[n].config) for n in runs},
                       "datasets": [str(d.path) for d in plan.data]}}
    report = jsonable(report, "ablations")
    text = json.dumps(report, indent=2, ensure_ascii=False, allow_nan=False) + "\n"
    markdown = _ablation_markdown(report)
    paths = [atomic_write(plan.out / "ablations.json", lambda tmp: Path(tmp).write_text(text, encoding="utf-8")),
             atomic_write(plan.out / "ablations.md", lambda tmp: Path(tmp).write_text(markdown, encoding="utf-8"))]
    return Report(report, markdown, paths)


def reproduce_ablations(out, algo: str = "rl+bc+cl", tables=TABLES, downsample=DOWNSAMPLE, networks=NETWORKS,
                        lambdas=LAMBDAS, scenarios=PAPER_SCENARIOS, episodes: int = 20, seed_eval: int = SEED_EVAL,
                        dataset_episodes: int = 50, bc_steps: int = BC_STEPS, rl_steps: int = RL_STEPS,
                        options: dict | None = None, progress: bool = False, warm_start: bool = False,
                        noise=None, cluster=None, warm_lr: float | None = None) -> Report:
    """``run_ablations(plan_ablations(...))``: the paper's ablation tables end to end, into the folder ``out``."""
    return run_ablations(plan_ablations(out, algo, tables, downsample, networks, lambdas, scenarios, episodes,
                                        seed_eval, dataset_episodes, bc_steps, rl_steps, options, warm_start, noise,
                                        warm_lr), progress, cluster)


# --------------------------------------------------------------------------------------------------------------
# The uncertainty study


NOISE = NoiseConfig(pose_sigma_xy=0.25, pose_sigma_yaw_deg=5.0, height_sigma=0.03, hole_rate=0.05)
"""The study's default noise: localization off by 25 cm and 5 degrees (one standard deviation), depth noise of 3 cm
and 5 % of the pixels without a reading."""
NOISE_LEVELS = (0.0, 0.5, 1.0, 2.0)
"""The figure's noise levels, as multiples of the study's noise; 0 and 1 are the table's two conditions."""
NOISE_EPISODES, EXPERT_EPISODES, DAGGER_EPISODES, FINETUNE_STEPS = 8, 20, 20, 600
"""Defaults of ``reproduce noise``: evaluation episodes per policy, scenario and level; SnP's clean episodes and
the DAgger episodes per paper scenario of the fine-tuning's data; its gradient steps. Sized so that the whole study
runs in about 10 minutes on one CPU core (Taichi backend; 9 min 44 s measured, docs/results/noise/)."""
FINETUNE_LR = 3e-4
"""The fine-tuning's learning rate: below bc's default (1e-3), so that it adapts the shipped net rather than
relearning it."""
DAGGER_SEED = 30000
"""The DAgger episodes' seeds: scenario i, episode k has seed 30000 + 1000 i + k, apart from every evaluation and
training seed the shipped policy saw (below 23000)."""
NOISE_POLICIES = ("snp", "agpnet", "agpnet_dagger")
"""The study's policies: SnP, the shipped policy, and the shipped policy fine-tuned by DAgger under the noise."""
NOISE_LABELS = {"snp": "SnP", "agpnet": "AGPNet (shipped)", "agpnet_dagger": "AGPNet + DAgger under noise"}
NOISE_RUN, NOISE_START = "agpnet_dagger", "agpnet_start.pt"
"""The fine-tuning run's folder in ``runs/``, and its starting checkpoint there: the shipped weights saved for
today's ``EnvConfig()`` (``policies.shipped_net``: a net depends on the observation alone, while
``TrainConfig.init`` needs a checkpoint made for the whole config the run trains under), without the outside mask
the fine-tuning trains without."""
_NOISE_OPTIONS = ("seed", "backend", "storage", "arch", "lr", "batch_size", "holdout", "checkpoint_every")
"""The TrainConfig fields the study's options may set (the rest is fixed by the shipped net it starts from)."""


def _level_name(policy: str, level: float) -> str:
    return f"{policy}@{level:g}"


@dataclass
class NoisePlan:
    """What ``run_noise`` does: checked by ``plan_noise``, nothing written yet."""

    out: Path
    noise: NoiseConfig
    levels: list[float]
    expert: ExpertData
    """SnP's own episodes, clean: the aggregate's first part (DAgger's D0)."""
    data: ExpertData
    """The DAgger data: the shipped policy driving under the noise, SnP's actions from the true state recorded."""
    run: Run
    """The fine-tuning: bc from the shipped net's weights on the DAgger data."""
    eval: EvalSettings


def plan_noise(out, noise: NoiseConfig = NOISE, levels=NOISE_LEVELS, scenarios=PAPER_SCENARIOS,
               episodes: int = NOISE_EPISODES, seed_eval: int = SEED_EVAL, dagger_episodes: int = DAGGER_EPISODES,
               finetune_steps: int = FINETUNE_STEPS, options: dict | None = None,
               expert_episodes: int = EXPERT_EPISODES) -> NoisePlan:
    """Check everything ``run_noise`` takes before anything is written. ``noise``: the study's noise (some must be
    active); ``levels``: the multiples of it evaluated for the figure (0 and 1, the table's conditions, are always
    among them); ``dagger_episodes``: episodes per paper scenario of the shipped policy under ``noise``, labelled by
    SnP from the true state (seeds ``DAGGER_SEED`` + 1000 i + k); ``expert_episodes``: SnP's own clean episodes per
    paper scenario (seeds ``DATASET_SEED`` + 1000 i + k), aggregated with them; ``finetune_steps``: bc gradient
    steps from the shipped net's weights on the aggregate; ``options``: the fine-tuning's ``seed``, ``lr`` (default ``FINETUNE_LR``), ``batch_size``,
    ``holdout``, ``checkpoint_every`` and the simulator's ``backend``, ``storage``, ``arch``."""
    # loads torch: imported on first use, the parsers import this module
    from ..policies.checkpoint import load_checkpoint
    from ..policies.train import TrainConfig

    out = _check_out(out)
    scenarios = _check_names(scenarios, SCENARIOS, "scenarios")
    episodes = _check_int(episodes, "episodes", 1)
    seed_eval = _check_int(seed_eval, "seed_eval", 0, 2**62)
    dagger_episodes = _check_int(dagger_episodes, "dagger_episodes", 1, 1000)
    expert_episodes = _check_int(expert_episodes, "expert_episodes", 1, 1000)
    finetune_steps = _check_int(finetune_steps, "finetune_steps", 1)
    options = _check_options(options)
    noise = noise_of(noise)
    if not noise.active:
        raise ValueError("noise: the study needs some noise (--pose-noise and/or --height-noise), got none")
    other = sorted(set(options) - set(_NOISE_OPTIONS))
    if other:
        raise ValueError(f"options may hold {list(_NOISE_OPTIONS)} for the noise study, got {other} (the fine-tuning "
                         f"starts from the shipped net, made for EnvConfig(): its network and episode limit are "
                         f"fixed)")
    values = list(levels) if isinstance(levels, Sequence) and not isinstance(levels, str) else None
    if not values or not all(is_number(v) and v >= 0 for v in values):
        raise ValueError(f"levels must be one or more finite numbers >= 0 (multiples of the noise), got {levels!r}")
    levels = sorted({float(v) for v in values} | {0.0, 1.0})
    for level in levels:
        noise.scaled(level)  # the hole rate is capped below 1: every level is a valid noise
    env = EnvConfig()
    shipped_net("agpnet", env)  # refuses a shipped net made for another observation
    _, shipped = load_checkpoint(SHIPPED["agpnet"])
    net = shipped["kwargs"]
    # Trained without the outside mask: the expert labels from the true view, and a pixel inside there may lie at
    # least half outside in the noisy view the learner sees (which the mask would refuse to learn); at act time
    # NetworkPolicy keeps to the pixels wholly inside anyway.
    fixed = {"policy_net": net["variant"], "lambda_sigma": float(net["lambda_sigma"]), "norm": net["norm"],
             "outside_mask": False, "lr": FINETUNE_LR}
    data = ExpertData(out / "dagger_noise.npz", env, dagger_episodes, actor="agpnet", label="snp", seed=DAGGER_SEED,
                      noise=noise)
    expert = ExpertData(out / "snp_clean.npz", env, expert_episodes)
    for d in (expert, data):
        d.check()
        _check_disjoint(d, scenarios, episodes, seed_eval)
    start = out / RUNS_DIR / NOISE_START
    config = TrainConfig(algo="bc", out=str(out / RUNS_DIR / NOISE_RUN), total_steps=finetune_steps,
                         dataset=(str(expert.path), str(data.path)), init=str(start), **{**fixed, **options})
    run = Run(NOISE_RUN, config, env, data)
    # the start is written by run_noise; until then the net it will hold is the one fixed above
    check_run(run if start.is_file() else dataclasses.replace(run, config=dataclasses.replace(config, init=None)),
              out / RUNS_DIR / ".reproduce-check")
    return NoisePlan(out, noise, levels, expert, data, run, EvalSettings(scenarios, episodes, seed_eval,
                                                                        *_sim_settings(options)))


def _sub_evaluation(result, names: dict[str, str], meta: dict):
    """The cells of ``result`` (an Evaluation) named by the keys of ``names``, renamed to its values."""
    return Evaluation({new: result.table[old] for old, new in names.items()}, meta,
                      values={new: result.values[old] for old, new in names.items() if old in result.values})


def run_noise(plan: NoisePlan, progress: bool = False) -> Report:
    """Collect the DAgger data (if absent), fine-tune the shipped policy on it (or resume), evaluate SnP, the
    shipped policy and the fine-tuned one at every noise level, and write ``noise.md`` (Table I's layout, clean
    and noisy side by side, with the paired comparisons), ``noise.json``, ``noise.csv`` and ``noise.png`` (the
    reward against the noise level) in ``plan.out``."""
    # loads torch: imported on first use, the parsers import this module
    from ..policies.checkpoint import save_checkpoint
    from ..policies.networks import PolicyNet

    ev, noise = plan.eval, plan.noise
    plan.expert.ensure(ev.backend, ev.storage, ev.arch, progress)
    plan.data.ensure(ev.backend, ev.storage, ev.arch, progress)
    start = Path(plan.run.config.init)
    if not start.is_file():  # the shipped weights in a net with the run's outside mask (a flag, no weights)
        shipped = shipped_net("agpnet", plan.run.env_config)
        net = PolicyNet(**{**shipped.constructor_args(), "outside_mask": plan.run.config.outside_mask})
        net.load_state_dict(shipped.state_dict())
        save_checkpoint(start, net, {"source": str(SHIPPED["agpnet"])}, config=plan.run.env_config)
    checkpoint = train_run(plan.run, progress)
    sources = {"snp": "snp", "agpnet": "agpnet", "agpnet_dagger": str(checkpoint)}
    entries = [Entry(_level_name(p, level), sources[p], plan.run.env_config, noise.scaled(level))
               for level in plan.levels for p in NOISE_POLICIES]
    result = ev.evaluate(entries, plan.out / EVAL_DIR, progress)
    base = {**ev.meta(), "config": config_dict(plan.run.env_config), "version": __version__, "format": FORMAT}
    clean = {**base, "policies": list(NOISE_POLICIES)}
    noisy = {**clean, "noise": noise.to_dict()}

    # Table I's layout: every policy clean and under the noise, side by side
    columns, labels = {}, {}
    for p in NOISE_POLICIES:
        for level, tag in ((0.0, "clean"), (1.0, "noisy")):
            name = p if level == 0 else f"{p} (noisy)"
            columns[_level_name(p, level)], labels[name] = name, f"{NOISE_LABELS[p]}, {tag}"
    table = _sub_evaluation(result, columns, {**base, "policies": list(columns.values())})
    paper = paper_table(table, labels)

    # Paired: each policy against the shipped one in each condition, and each policy noisy against clean
    comparisons = {}
    for level, tag, meta in ((1.0, "noisy", noisy), (0.0, "clean", clean)):
        sub = _sub_evaluation(result, {_level_name(p, level): p for p in NOISE_POLICIES}, meta)
        comparisons[f"{tag}: against agpnet"] = paired([sub], "agpnet")
    effect = {}
    for p in NOISE_POLICIES:
        sub = _sub_evaluation(result, {_level_name(p, 0.0): "clean", _level_name(p, 1.0): "noisy"}, clean)
        effect[p] = paired([sub], "clean")["noisy"]
    comparisons["noise effect: noisy against clean"] = effect

    # The figure: reward (scenarios pooled) against the level, one standard error as the bar
    n = ev.episodes * len(ev.scenarios)
    curves = {}
    for p in NOISE_POLICIES:
        points = []
        for level in plan.levels:
            stats = pooled({s: result.table[_level_name(p, level)][s]["reward"] for s in ev.scenarios})
            points.append((stats["mean"], stats["std"] / math.sqrt(n)))
        curves[NOISE_LABELS[p]] = points
    figure = noise_figure(plan.levels, curves, plan.out / "noise.png",
                          xlabel=f"noise level (x {noise.describe()})", ylabel="reward (scenarios pooled)",
                          title=f"{n} episodes per point ({', '.join(ev.scenarios)})\nbars: ± one standard error")

    trained = {name: trained_noise(source) for name, source in sources.items()}
    meta = {**base, "policies": list(result.table), "noise": noise.to_dict(), "levels": plan.levels,
            "entries": {e.name: {"policy": e.policy, "level": level, "noise": e.noise.to_dict()}
                        for e, level in zip(entries, [lv for lv in plan.levels for _ in NOISE_POLICIES])},
            "trained_noise": trained, "paired": comparisons, "dataset": [str(plan.expert.path), str(plan.data.path)],
            "train": dataclasses.asdict(plan.run.config), "checkpoint": str(checkpoint)}
    evaluation = Evaluation(result.table, meta, values=result.values)
    sections = [f"# Grading under uncertainty (reproduced)\n\nNoise (level 1): {noise.describe()}; the policies: "
                f"SnP, the shipped AGPNet policy, and AGPNet fine-tuned by DAgger under the noise (bc from its "
                f"weights, {plan.run.config.total_steps} steps, on {plan.data.episodes} episodes per scenario that "
                f"it drove under the noise, labelled with SnP's actions from the true state, plus "
                f"{plan.expert.episodes} clean SnP episodes per scenario).", paper]
    for title, comparison in comparisons.items():
        baseline = "clean" if title.startswith("noise effect") else "agpnet"
        sections.append(f"## Paired, {title}\n\n{paired_markdown(comparison, baseline)}")
    rows = ["| policy | " + " | ".join(f"level {level:g}" for level in plan.levels) + " |",
            "|---|" + "|".join(["---:"] * len(plan.levels)) + "|"]
    for label, points in curves.items():
        rows.append(f"| {label} | " + " | ".join(f"{m:.2f} ± {se:.2f}" for m, se in points) + " |")
    sections.append("## Reward against the noise level\n\nMean reward over the scenarios' episodes ± one standard "
                    f"error; level L multiplies every noise level (hole rate capped below 1). Figure: "
                    f"`{figure.name}`.\n\n" + "\n".join(rows))
    sections.append(f"## Long form\n\n{to_markdown(evaluation)}")
    text = "\n\n".join(sections) + "\n"
    paths = [write_json(evaluation, plan.out / "noise.json"), write_csv(evaluation, plan.out / "noise.csv"),
             atomic_write(plan.out / "noise.md", lambda tmp: Path(tmp).write_text(text, encoding="utf-8")), figure]
    return Report(evaluation, paper, paths)


def reproduce_noise(out, noise: NoiseConfig = NOISE, levels=NOISE_LEVELS, scenarios=PAPER_SCENARIOS,
                    episodes: int = NOISE_EPISODES, seed_eval: int = SEED_EVAL, dagger_episodes: int = DAGGER_EPISODES,
                    finetune_steps: int = FINETUNE_STEPS, options: dict | None = None,
                    progress: bool = False, expert_episodes: int = EXPERT_EPISODES) -> Report:
    """``run_noise(plan_noise(...))``: the uncertainty study end to end, into the folder ``out``."""
    return run_noise(plan_noise(out, noise, levels, scenarios, episodes, seed_eval, dagger_episodes, finetune_steps,
                                options, expert_episodes), progress)


__all__ = ["DOWNSAMPLE", "LAMBDAS", "NETWORKS", "NOISE", "NOISE_LEVELS", "PAPER_SCENARIOS", "TABLES", "Entry",
           "ExpertData", "NoisePlan", "Report", "Run", "algo_label", "check_run", "env_config", "evaluate_policies",
           "make_run", "paper_table", "plan_ablations", "plan_noise", "plan_table", "pooled", "reproduce_ablations",
           "reproduce_noise", "reproduce_table", "run_ablations", "run_noise", "run_table", "train_run"]
