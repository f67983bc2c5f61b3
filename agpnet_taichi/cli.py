"""The ``agpnet`` command line."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path


def _demo(args) -> int:
    from .demo import GRADING_SCENARIO, run_grading_demo
    from .evaluate import to_markdown

    demo = run_grading_demo(Path(args.out), episodes=args.episodes, seed=args.seed, backend=args.backend,
                            arch=args.arch, max_actions=args.max_actions, progress=True)
    print(to_markdown(demo.evaluation))
    episode = demo.evaluation.episodes["snp"][GRADING_SCENARIO][0]
    state = "done" if episode.done else "failed" if episode.failed else "truncated"
    print(f"\nsnp on {GRADING_SCENARIO}, episode 0 (seed {episode.seed}): {episode.length} actions, {state}")
    for path in demo.figures:
        print(f"figure: {path}")
    return 0


def _pushes(args) -> int:
    from .demo import format_table, run_pushes

    results = run_pushes(Path(args.out), size=args.size, piles=args.piles, seed=args.seed, arch=args.arch)
    print(format_table(results))
    print(f"figure: {args.out}")
    return 0


def _info(args) -> int:
    from . import __version__
    from .kernels import runtime

    print(f"agpnet-taichi {__version__}; Taichi arch for arch={args.arch!r}: {runtime.resolve_arch(args.arch)}")
    return 0


def _config(args):
    """The default ``EnvConfig``, with ``--max-actions`` where given."""
    import dataclasses

    from .env import EnvConfig

    config = EnvConfig()
    return config if args.max_actions is None else dataclasses.replace(config, max_actions=args.max_actions)


def _noise(args, default=None):
    """The ``NoiseConfig`` of ``--pose-noise`` and ``--height-noise`` (each level already checked by
    ``_noise_level``; here the hole rate's range), or ``default`` where neither was given (None: no noise); a bad
    value stops with the parser's error, naming the flag, before anything runs."""
    from .uncertainty import NO_NOISE, NoiseConfig

    pose, height = getattr(args, "pose_noise", None), getattr(args, "height_noise", None)
    if pose is None and height is None:
        return NO_NOISE if default is None else default
    try:
        return NoiseConfig(*(pose or (0.0, 0.0)), *(height or (0.0, 0.0)))
    except ValueError as err:
        args.parser.error(str(err))


def _ray_flags(parser, what: str) -> None:
    """--ray [ADDRESS] and --workers N (``distributed``)."""
    parser.add_argument("--ray", nargs="?", const="auto", default=None, metavar="ADDRESS",
                        help=f"run {what} on Ray: 'auto' (the default when given alone) starts a local cluster "
                             "sized to this machine, HOST:PORT joins a running one (docs/distributed.md; needs "
                             "the distributed extra)")
    parser.add_argument("--workers", type=_positive_int, default=None,
                        help="with --ray: shards (tasks of one CPU each) per policy and scenario (default: the "
                             "cluster's CPUs)")


def _check_ray(args) -> None:
    """--workers only with --ray; --ray's address, Ray itself and the cluster joined (``ray_cluster.connect``), or
    the parser's error, before anything runs."""
    from .ray_cluster import connect

    if args.ray is None:
        if args.workers is not None:
            args.parser.error("--workers needs --ray")
        return
    try:
        connect(args.ray)
    except (ValueError, RuntimeError) as err:
        args.parser.error(f"--ray: {err}")


def _evaluate(args) -> int:
    from .evaluate import evaluate, to_markdown, write_csv, write_json

    if args.figures:
        from .figures import write_episode_figures  # before the episodes run: fail early where it is missing
    config = _config(args)
    _check_ray(args)
    result = evaluate(args.policy, args.scenario, args.episodes, seed=args.seed, config=config, backend=args.backend,
                      storage=args.storage, arch=args.arch, num_envs=args.num_envs, progress=True,
                      record_maps=(0,) if args.figures else (), noise=_noise(args), sample=args.sample,
                      ray=args.ray, workers=args.workers)
    print(to_markdown(result))
    if args.json:
        print(f"json: {write_json(result, args.json)}")
    if args.csv:
        print(f"csv: {write_csv(result, args.csv)}")
    if args.figures:
        for policy in args.policy:
            for scenario in args.scenario:
                episode = result.episodes[policy][scenario][0]
                for path in write_episode_figures(episode, config, Path(args.figures), f"{policy}_{scenario}_ep0"):
                    print(f"figure: {path}")
    return 0


def _paired(args) -> int:
    from .evaluate import paired, paired_markdown, read_json

    evaluations = []
    for path in args.files:
        try:
            evaluations.append(read_json(path))
        except (OSError, ValueError) as error:
            args.parser.error(f"FILE {path} must be an agpnet evaluate --json file: {error}")
    try:
        result = paired(evaluations, args.baseline, args.metric)
    except ValueError as error:
        args.parser.error(f"{error} (evaluation i is FILE i, from 0: {' '.join(args.files)})")
    print(paired_markdown(result, args.baseline, args.metric))
    return 0


def _render(args) -> int:
    from .figures import write_episode_figures
    from .rollout import run_episodes

    config = _config(args)
    (episode,) = run_episodes(args.policy, args.scenario, 1, seed=args.seed, config=config, backend=args.backend,
                              storage=args.storage, arch=args.arch, record_maps=True, noise=_noise(args))
    print(f"{args.policy} on {args.scenario}, seed {args.seed}: {episode.length} actions, volume "
          f"{episode.volume:.3f} m^3, height {episode.height:.4f} m, time {episode.time:.1f} s, reward "
          f"{episode.total_reward:.2f}, {'done' if episode.done else 'failed' if episode.failed else 'truncated'}")
    prefix = f"{Path(args.policy).stem}_{args.scenario}_seed{args.seed}"  # a checkpoint's file stem
    for path in write_episode_figures(episode, config, Path(args.out), prefix):
        print(f"figure: {path}")
    return 0


def _collect(args) -> int:
    from .dataset import collect_dataset, load_dataset

    config = _config(args)
    path = collect_dataset(args.policy, args.scenario, args.episodes, seed=args.seed, config=config,
                           backend=args.backend, storage=args.storage, arch=args.arch, num_envs=args.num_envs,
                           out=args.out, progress=True, label=args.label, noise=_noise(args))
    data = load_dataset(path, config)
    print(f"dataset: {path}: {data.episodes()} episodes, {len(data)} steps "
          f"({int(data.episode_done.sum())} done, {int(data.episode_failed.sum())} failed, "
          f"{int(data.episode_truncated.sum())} truncated)")
    return 0


def _evaluation_flags(parser, scenarios, episodes: int, per: str, seeds_note: str = "") -> None:
    """--scenario, --episodes and --seed-eval of the reproduce commands."""
    from .reproduce import SEED_EVAL
    from .scenarios import SCENARIOS

    parser.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=scenarios,
                        help=f"evaluation scenarios (default {' '.join(scenarios)})")
    parser.add_argument("--episodes", type=_positive_int, default=episodes,
                        help=f"evaluation episodes per {per} (default {episodes})")
    parser.add_argument("--seed-eval", type=int, default=SEED_EVAL,
                        help=f"evaluation episode k is reset with this + k (default {SEED_EVAL}{seeds_note})")


def _train(args) -> int:
    from .policies.train import TrainConfig, check_config, train

    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if f.name != "noise"}
    for name in ("dataset", "scenario"):  # nargs="+": one value as itself, several as a tuple
        if isinstance(fields[name], list):
            fields[name] = fields[name][0] if len(fields[name]) == 1 else tuple(fields[name])
    config = TrainConfig(**fields, noise=_noise(args))
    try:
        prepared = check_config(config, args.resume)
    except ValueError as err:
        args.parser.error(str(err))
    if args.ray is not None and config.workers is None:
        args.parser.error("--ray needs --workers")
    if config.workers is not None:
        from .ray_cluster import connect

        try:
            connect(args.ray or "auto")
        except (ValueError, RuntimeError) as err:
            args.parser.error(f"--ray: {err}")
    summary = train(config, resume=args.resume, progress=True, stop_after=args.stop_after, prepared=prepared,
                    ray=args.ray or "auto")
    state = "complete" if summary["complete"] else "stopped (continue with --resume)"
    print(f"train {args.algo}: {summary['out']}: update {summary['update']} of {summary['total_updates']}, {state}")
    print(f"checkpoint: {Path(args.out) / 'checkpoint.pt'}")
    return 0


def _reproduce(args) -> int:
    from . import reproduce

    if args.reproduce == "noise":
        options = {f: getattr(args, f) for f in ("backend", "storage", "arch", "seed")}
        if args.lr is not None:
            options["lr"] = args.lr
        try:
            plan = reproduce.plan_noise(args.out, noise=_noise(args, reproduce.NOISE), levels=args.levels,
                                        scenarios=args.scenario, episodes=args.episodes, seed_eval=args.seed_eval,
                                        dagger_episodes=args.dagger_episodes, finetune_steps=args.finetune_steps,
                                        options=options, expert_episodes=args.expert_episodes)
        except ValueError as err:
            args.parser.error(str(err))
        report = reproduce.run_noise(plan, progress=True)
        print(report.markdown)
        for path in report.paths:
            print(f"wrote: {path}")
        return 0
    options = {f: getattr(args, f) for f in ("num_envs", "num_steps", "num_minibatches", "update_epochs", "backend",
                                             "storage", "arch", "seed", "max_actions", "policy_net", "value_net",
                                             "lambda_sigma", "outside_mask")}
    options["scenario"] = args.scenario_train
    common = dict(scenarios=args.scenario, episodes=args.episodes, seed_eval=args.seed_eval,
                  dataset_episodes=args.dataset_episodes, bc_steps=args.bc_steps, rl_steps=args.rl_steps,
                  options=options, warm_start=args.warm_start, noise=_noise(args))
    try:
        if args.reproduce == "table":
            plan = reproduce.plan_table(args.out, algos=args.algos, dataset=args.dataset, **common)
        else:
            plan = reproduce.plan_ablations(args.out, algo=args.algo, tables=args.tables, **common)
    except ValueError as err:
        args.parser.error(str(err))
    if args.train_cpus is not None and args.ray is None:
        args.parser.error("--train-cpus needs --ray")
    _check_ray(args)
    cluster = None
    if args.ray is not None:
        from .distributed import Cluster

        cluster = Cluster(args.ray, args.workers, args.train_cpus)
    run = reproduce.run_table if args.reproduce == "table" else reproduce.run_ablations
    report = run(plan, progress=True, cluster=cluster)
    print(report.markdown)
    for path in report.paths:
        print(f"wrote: {path}")
    return 0


def _compare(args) -> int:
    from .hardware.compare import compare_session, to_markdown, write_report

    if Path(args.out).exists() and not Path(args.out).is_dir():
        args.parser.error(f"--out must be a folder (or not exist yet), got the file {args.out}")
    try:
        comparison = compare_session(args.session, backends=args.backend, arch=args.arch)
    except ValueError as err:
        args.parser.error(str(err))
    print(to_markdown(comparison))
    for path in write_report(comparison, args.out):
        print(f"wrote: {path}")
    return 0


def _fidelity(args) -> int:
    from .io import atomic_write

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        args.parser.error(f"--out must be a folder (or not exist yet), got the file {args.out}")
    if args.physics:
        from .physics_suite import physics_json, physics_markdown, physics_report

        report = physics_report(arch=args.arch, shared=None if args.shared is None else Path(args.shared))
        text = physics_markdown(report)
        print(text)
        data = physics_json(report)
        for name, body in (("physics.md", text + "\n"), ("physics.json", data)):
            path = atomic_write(out / name, lambda tmp, body=body: Path(tmp).write_text(body, encoding="utf-8"))
            print(f"wrote: {path}")
        return 0
    config = _config(args)
    if args.sweep:
        import json

        from .physics_suite import sensitivity_markdown, sensitivity_sweep

        sweep = sensitivity_sweep(episodes=args.episodes, scenario=args.scenario[0], seed=args.seed, arch=args.arch,
                                  config=config)
        text = sensitivity_markdown(sweep)
        print(text)
        for name, body in (("sweep.md", text + "\n"), ("sweep.json", json.dumps(sweep, indent=2) + "\n")):
            path = atomic_write(out / name, lambda tmp, body=body: Path(tmp).write_text(body, encoding="utf-8"))
            print(f"wrote: {path}")
        return 0
    from .fidelity import fidelity_report, to_markdown, write_report

    try:
        report = fidelity_report(args.policy, args.scenario, args.episodes, seed=args.seed, config=config,
                                 arch=args.arch, reverse=not args.no_reverse)
    except ValueError as err:
        args.parser.error(str(err))
    print(to_markdown(report))
    for path in write_report(report, config, out):
        print(f"wrote: {path}")
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return value


def _noise_level(text: str) -> float:
    """A noise level: a finite number >= 0 (argparse names the flag in its error)."""
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def _noise_flags(parser, what: str, default: str = "none") -> None:
    """``--pose-noise SIGMA_XY SIGMA_YAW_DEG`` and ``--height-noise SIGMA HOLE_RATE`` (``uncertainty.NoiseConfig``)."""
    parser.add_argument("--pose-noise", nargs=2, type=_noise_level, metavar=("SIGMA_XY", "SIGMA_YAW_DEG"),
                        help=f"{what} under localization noise: the believed pose off by Gaussian errors of SIGMA_XY "
                             f"m (x and y) and SIGMA_YAW_DEG degrees, drawn anew for every observation (the view "
                             f"and the action's pixels at the believed pose, the legs at the true one; default "
                             f"{default})")
    parser.add_argument("--height-noise", nargs=2, type=_noise_level, metavar=("SIGMA", "HOLE_RATE"),
                        help=f"{what} under depth-camera noise: Gaussian noise of SIGMA m on the observed dH and a "
                             f"share HOLE_RATE in [0, 1) of its pixels without a reading (default {default})")


def _config_flags(parser, cls, names) -> None:
    """The flags of the dataclass ``cls``'s fields ``names``, from their declaration (``policies.train._option``):
    --name-with-dashes, the field's default (a required field without one: a required flag), its help with
    "(default X)" appended, and its choices, nargs, type or kind; a bool that defaults to True gives --no-NAME."""
    for f in dataclasses.fields(cls):
        if f.name not in names:
            continue
        meta, flag = f.metadata, "--" + f.name.replace("_", "-")
        if isinstance(f.default, bool):
            parser.add_argument(f"--no-{f.name.replace('_', '-')}", dest=f.name, action="store_false",
                                help=meta["help"])
            continue
        required = f.default is dataclasses.MISSING
        given = None if required else f.default
        kwargs = {"required": required, "default": given, **{k: meta[k] for k in ("choices", "nargs") if k in meta}}
        default_text = "" if given is None else f" (default {given:g})" if isinstance(given, float) \
            else f" (default {given})"
        kind = _positive_int if meta.get("kind") == "positive" else meta.get("type", type(given))
        if kind is not type(None) and kind is not str:  # strings need no conversion
            kwargs["type"] = kind
        parser.add_argument(flag, help=meta["help"] + default_text, **kwargs)


def _policy(text: str) -> str:
    """A policy name or the path of a checkpoint file (``make_policy`` reads the checkpoint itself)."""
    from .policies import NAMES, is_checkpoint_path

    if text not in NAMES and not is_checkpoint_path(text):
        raise argparse.ArgumentTypeError(f"must be one of {NAMES} or the path of a checkpoint file, got {text!r}")
    return text


def _run_options(parser, num_envs: bool = True) -> None:
    """The simulator options the evaluate, render and collect commands share."""
    from .kernels import STORAGES
    from .kernels.runtime import ARCHS
    from .sim import BACKENDS

    parser.add_argument("--backend", choices=BACKENDS, default="taichi", help="soil simulator (default taichi)")
    parser.add_argument("--storage", choices=STORAGES, default="ndarray", help="height grids (default ndarray)")
    parser.add_argument("--arch", choices=ARCHS, default="auto")
    if num_envs:
        parser.add_argument("--num-envs", type=_positive_int, default=None,
                            help="sites stepped together (default min(episodes, 16))")
    parser.add_argument("--max-actions", type=_positive_int, default=None,
                        help="truncate episodes after this many actions (default: EnvConfig's)")


def main(argv: list[str] | None = None) -> int:
    from .evaluate import METRICS
    from .kernels.runtime import ARCHS
    from .policies import NAMES, POLICIES
    from .policies.train import TrainConfig
    from .scenarios import SCENARIOS
    from .sim import BACKENDS

    parser = argparse.ArgumentParser(prog="agpnet", description="Autonomous grading simulator and learners.")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="SnP (and the random policy) grading seeded Init sites: print the metrics "
                                       "table, write the figures of SnP's episode 0")
    demo.add_argument("--out", default="agpnet_demo", help="folder for the figures (default: agpnet_demo/)")
    demo.add_argument("--episodes", type=_positive_int, default=2, help="episodes per policy (default 2)")
    demo.add_argument("--seed", type=int, default=0, help="episode k is reset with seed + k (default 0)")
    demo.add_argument("--arch", choices=ARCHS, default="auto")
    demo.add_argument("--backend", choices=BACKENDS, default="taichi", help="soil simulator (default taichi)")
    demo.add_argument("--max-actions", type=_positive_int, default=None,
                      help="truncate episodes after this many actions (default: EnvConfig's)")
    demo.set_defaults(run=_demo)
    pushes = sub.add_parser("pushes", help="push seeded Gaussian piles in both backends; print figures, write a PNG")
    pushes.add_argument("--out", default="agpnet_demo.png", help="PNG to write (default: agpnet_demo.png)")
    pushes.add_argument("--size", type=_positive_int, default=128, help="site size in 5 cm cells (default 128)")
    pushes.add_argument("--piles", type=_positive_int, default=3, help="number of piles (default 3)")
    pushes.add_argument("--seed", type=int, default=0)
    pushes.add_argument("--arch", choices=ARCHS, default="auto")
    pushes.set_defaults(run=_pushes)
    info = sub.add_parser("info", help="version and the Taichi architecture that would be used")
    info.add_argument("--arch", choices=ARCHS, default="auto")
    info.set_defaults(run=_info)
    paper = ["init", "continuous", "edge"]
    ev = sub.add_parser("evaluate", help="every policy on every scenario over the same seeded episodes; print the "
                                         "table, write JSON, CSV and figures")
    ev.add_argument("--policy", nargs="+", type=_policy, default=list(POLICIES),
                    help=f"names from {NAMES} or checkpoint files")
    ev.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=paper)
    ev.add_argument("--episodes", type=_positive_int, default=50, help="episodes per policy and scenario (default 50)")
    ev.add_argument("--seed", type=int, default=0, help="episode k is reset with seed + k (default 0)")
    ev.add_argument("--json", help="write the table and its meta as JSON to this file")
    ev.add_argument("--csv", help="write the table as CSV (policy, scenario, metric, mean, std) to this file")
    ev.add_argument("--figures", help="write figures of episode 0 of every policy and scenario into this folder")
    ev.add_argument("--sample", action="store_true",
                    help="network policies draw their actions from their heads (the stochastic policy PPO "
                         "trains), each episode from a generator seeded by its reset seed, instead of the argmax")
    _run_options(ev)
    _ray_flags(ev, "the episodes, in shards")
    _noise_flags(ev, "run every episode")
    ev.set_defaults(run=_evaluate, parser=ev)
    pair = sub.add_parser("paired", help="every policy of one or more evaluate --json files against a baseline, "
                                         "episode by episode: mean difference, its standard error, better / worse "
                                         "episodes and the sign test")
    pair.add_argument("files", nargs="+", metavar="FILE", help="agpnet evaluate --json files (pooled; say, one per "
                                                               "seed set)")
    pair.add_argument("--baseline", default="snp", help="the policy compared against (default snp)")
    pair.add_argument("--metric", choices=METRICS, default="reward", help="the metric compared (default reward)")
    pair.set_defaults(run=_paired, parser=pair)
    render = sub.add_parser("render", help="run one episode and write its figures")
    render.add_argument("--policy", type=_policy, default="snp", help=f"a name from {NAMES} or a checkpoint file")
    render.add_argument("--scenario", choices=SCENARIOS, default="init")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--out", required=True, help="folder for the figures")
    _run_options(render, num_envs=False)
    _noise_flags(render, "run the episode (the figures show the true soil and path)")
    render.set_defaults(run=_render, parser=render)
    collect = sub.add_parser("collect", help="run a policy (the SnP expert) and write its episodes as a dataset")
    collect.add_argument("--policy", type=_policy, default="snp",
                         help=f"the acting policy: a name from {NAMES} or a checkpoint file (default snp)")
    collect.add_argument("--label", type=_policy, default=None,
                         help="record this policy's actions (the expert's, e.g. snp) on the states --policy "
                              "visits: DAgger's aggregation step (default: --policy's own actions)")
    collect.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=paper)
    collect.add_argument("--episodes", type=_positive_int, default=150, help="episodes per scenario (default 150)")
    collect.add_argument("--seed", type=int, default=0)
    collect.add_argument("--out", required=True, help="dataset file (.npz) to write")
    _run_options(collect)
    _noise_flags(collect, "run the episodes (the dataset holds the noisy observations)")
    collect.set_defaults(run=_collect, parser=collect)
    tr = sub.add_parser("train", help="train a learner (bc, rl, their hybrids) into a run folder: TensorBoard logs, "
                                      "checkpoints, --resume")
    _config_flags(tr, TrainConfig, [f.name for f in dataclasses.fields(TrainConfig) if f.name != "noise"])
    tr.add_argument("--ray", default=None, metavar="ADDRESS",
                    help="with --workers: the Ray cluster, 'auto' (the default) a local one sized to this machine, "
                         "HOST:PORT a running one (docs/distributed.md)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its training state")
    tr.add_argument("--stop-after", type=_positive_int, default=None,
                    help="stop (with a checkpoint) once the update counter reaches this; --resume continues")
    _noise_flags(tr, "rl*: train in envs")
    tr.set_defaults(run=_train, parser=tr)
    from .reproduce import BC_STEPS, RL_STEPS, SEED_EVAL, TABLES

    rep = sub.add_parser("reproduce", help="the paper's runs and tables end to end: train, evaluate, write Table I "
                                           "or the ablations")
    rep_sub = rep.add_subparsers(dest="reproduce", required=True)
    rep_table = rep_sub.add_parser("table", help="train every algo, evaluate them and SnP, write table1.md/.json/.csv")
    rep_table.add_argument("--algos", nargs="+", default=None,
                           help="algos to train (default all: bc, bc+cl, rl, rl+bc, rl+bc+cl, rl+bc+cl+res, "
                                "rl+bc+res, rl+cl, rl+res)")
    rep_table.add_argument("--dataset", default=None,
                           help="expert dataset (agpnet collect); default OUT/snp_dataset.npz, collected if absent")
    rep_abl = rep_sub.add_parser("ablations", help="train one algo over the paper's ablations, write "
                                                   "ablations.md/.json")
    rep_abl.add_argument("--algo", default="rl+bc+cl", help="the algo ablated (default rl+bc+cl, as the paper)")
    rep_abl.add_argument("--tables", nargs="+", choices=TABLES, default=list(TABLES),
                         help="which ablations (default all three)")
    for p, episodes, dataset_episodes in ((rep_table, 50, 150), (rep_abl, 20, 50)):
        p.add_argument("--out", required=True, help="folder for the runs, the evaluations and the tables")
        _evaluation_flags(p, paper, episodes, "policy and scenario", ", apart from the expert data")
        p.add_argument("--dataset-episodes", type=_positive_int, default=dataset_episodes,
                       help=f"SnP episodes per scenario of the expert data collected (default {dataset_episodes})")
        p.add_argument("--bc-steps", type=_positive_int, default=BC_STEPS,
                       help=f"bc, bc+cl: gradient steps (default {BC_STEPS})")
        p.add_argument("--rl-steps", type=_positive_int, default=RL_STEPS, help=f"rl*: env steps (default {RL_STEPS})")
        _config_flags(p, TrainConfig, ("num_envs", "num_steps", "num_minibatches", "update_epochs", "seed",
                                       "policy_net", "value_net", "lambda_sigma", "outside_mask", "backend",
                                       "storage", "arch", "max_actions"))
        p.add_argument("--scenario-train", choices=SCENARIOS, default="random", help="rl: training scenario "
                                                                                     "(default random)")
        p.add_argument("--warm-start", action="store_true",
                       help="start the rl algos with bc from a bc run (--bc-steps on the same data, group norm) "
                            "instead of from scratch (the paper's)")
        _noise_flags(p, "collect the expert data, train the rl algos and evaluate")
        _ray_flags(p, "the datasets, the training runs (tasks of --train-cpus CPUs) and the evaluations")
        p.add_argument("--train-cpus", type=_positive_int, default=None,
                       help="with --ray: CPUs (and torch and Taichi threads) of each training run's task (default: "
                            "this machine's torch threads, as a local run; the checkpoints equal the local ones "
                            "only at the same thread count)")
        p.set_defaults(run=_reproduce, parser=p)
    from .kernels import STORAGES
    from .reproduce import (DAGGER_EPISODES, EXPERT_EPISODES, FINETUNE_LR, FINETUNE_STEPS, NOISE, NOISE_EPISODES,
                            NOISE_LEVELS)

    rep_noise = rep_sub.add_parser(
        "noise", help="the uncertainty study: SnP, the shipped policy and the shipped policy fine-tuned by DAgger "
                      "under noise, each evaluated with and without it; writes noise.md/.json/.csv and noise.png "
                      "(reward against the noise level)")
    rep_noise.add_argument("--out", required=True, help="folder for the DAgger data, the run, the evaluations and "
                                                        "the tables")
    _noise_flags(rep_noise, "the study's noise (level 1); collect the DAgger data and evaluate",
                 default=f"{NOISE.pose_sigma_xy:g} {NOISE.pose_sigma_yaw_deg:g} and {NOISE.height_sigma:g} "
                         f"{NOISE.hole_rate:g}; giving one flag sets the other to none")
    rep_noise.add_argument("--levels", nargs="+", type=_noise_level, default=list(NOISE_LEVELS),
                           help=f"noise levels of the figure, multiples of the study's noise (default "
                                f"{' '.join(f'{v:g}' for v in NOISE_LEVELS)}; 0 and 1 are always run)")
    _evaluation_flags(rep_noise, paper, NOISE_EPISODES, "policy, scenario and level")
    rep_noise.add_argument("--dagger-episodes", type=_positive_int, default=DAGGER_EPISODES,
                           help=f"episodes per scenario the shipped policy drives under the noise, labelled by SnP "
                                f"from the true state (default {DAGGER_EPISODES})")
    rep_noise.add_argument("--expert-episodes", type=_positive_int, default=EXPERT_EPISODES,
                           help=f"SnP's clean episodes per scenario, aggregated with them (default {EXPERT_EPISODES})")
    rep_noise.add_argument("--finetune-steps", type=_positive_int, default=FINETUNE_STEPS,
                           help=f"bc gradient steps from the shipped net's weights (default {FINETUNE_STEPS})")
    rep_noise.add_argument("--lr", type=float, default=None,
                           help=f"the fine-tuning's learning rate (default {FINETUNE_LR:g})")
    rep_noise.add_argument("--seed", type=int, default=0, help="the fine-tuning's seed (default 0)")
    rep_noise.add_argument("--backend", choices=BACKENDS, default="taichi", help="soil simulator (default taichi)")
    rep_noise.add_argument("--storage", choices=STORAGES, default="ndarray", help="height grids (default ndarray)")
    rep_noise.add_argument("--arch", choices=ARCHS, default="auto")
    rep_noise.set_defaults(run=_reproduce, parser=rep_noise)
    cmp = sub.add_parser("compare", help="replay a prototype session in the simulator from its first measured height "
                                         "map; print height RMSE, MAE, bias, p95, volume, graded IoU and Chamfer per "
                                         "step and backend, write compare.json and compare.png (Fig. 1)")
    cmp.add_argument("session", help="session file (.npz, hardware.session)")
    cmp.add_argument("--backend", nargs="+", choices=BACKENDS, default=list(BACKENDS),
                     help="soil simulators to replay on (default: both)")
    cmp.add_argument("--arch", choices=ARCHS, default="cpu", help="Taichi architecture (default cpu)")
    cmp.add_argument("--out", default="agpnet_compare", help="folder for compare.json and compare.png "
                                                             "(default: agpnet_compare/)")
    cmp.set_defaults(run=_compare, parser=cmp)
    fid = sub.add_parser("fidelity", help="the Taichi simulator against the light one: the same seeded actions "
                                          "replayed on both (height RMSE, volume left, time per action per step), "
                                          "each policy's metrics on each and whether their ranking changes; "
                                          "--physics: the physical validation suite instead")
    fid.add_argument("--policy", nargs="+", type=_policy, default=["snp", "agpnet"],
                     help=f"names from {NAMES} or checkpoint files (default snp agpnet)")
    fid.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=paper)
    fid.add_argument("--episodes", type=_positive_int, default=5, help="episodes per policy and scenario (default 5)")
    fid.add_argument("--seed", type=int, default=0, help="episode k is reset with seed + k (default 0)")
    fid.add_argument("--out", default="agpnet_fidelity", help="folder for fidelity.md, fidelity.json and the "
                                                              "figures (default: agpnet_fidelity/)")
    fid.add_argument("--arch", choices=ARCHS, default="auto")
    fid.add_argument("--max-actions", type=_positive_int, default=None,
                     help="truncate episodes after this many actions (default: EnvConfig's)")
    fid.add_argument("--no-reverse", action="store_true",
                     help="skip replaying the light episodes' actions on taichi")
    fid.add_argument("--physics", action="store_true",
                     help="run the physical validation suite (agpnet_taichi.physics_suite) instead; writes "
                          "physics.md and physics.json into --out")
    fid.add_argument("--shared", default=None, help="--physics: the shared data folder (default: the suite's)")
    fid.add_argument("--sweep", action="store_true",
                     help="instead: SnP's metrics while the repose angle, particle friction and blade capacity vary "
                          "one at a time (--episodes on the first --scenario, taichi); writes sweep.md and "
                          "sweep.json")
    fid.set_defaults(run=_fidelity, parser=fid)
    args = parser.parse_args(argv)
    if args.command == "demo" and Path(args.out).exists() and not Path(args.out).is_dir():
        parser.error(f"--out must be a folder (or not exist yet), got the file {args.out}")
    if args.command == "pushes" and args.size < 32:
        parser.error("--size must be at least 32 cells (the dozer needs room)")
    for option in ("policy", "scenario"):
        names = getattr(args, option, None)
        if isinstance(names, list) and len(set(names)) != len(names):
            parser.error(f"--{option} must name each choice at most once, got {' '.join(names)}")
    return args.run(args)


if __name__ == "__main__":
    raise SystemExit(main())
