"""``agpnet evaluate``, ``paired``, ``render`` and ``collect``: policies in the environment, and their comparison."""

from __future__ import annotations

from pathlib import Path

from ..env.dataset import load_dataset
from ..env.scenarios import SCENARIOS
from ..policies import NAMES, POLICIES
from .options import PAPER, check_ray, env_config, noise, noise_flags, policy_arg, positive_int, ray_flags, run_options


def run_evaluate(args) -> int:
    # command code, imported when the command runs (the cli's pattern: no command code at a module's top)
    from ..experiments.evaluate import evaluate, to_markdown, write_csv, write_json

    if args.figures:
        # before the episodes run: fail early where it is missing
        from ..experiments.figures import write_episode_figures
    config = env_config(args)
    check_ray(args)
    result = evaluate(args.policy, args.scenario, args.episodes, seed=args.seed, config=config, backend=args.backend,
                      storage=args.storage, arch=args.arch, num_envs=args.num_envs, progress=True,
                      record_maps=(0,) if args.figures else (), noise=noise(args), sample=args.sample,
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


def run_paired(args) -> int:
    # command code, imported when the command runs (the cli's pattern: no command code at a module's top)
    from ..experiments.evaluate import paired, paired_markdown, read_json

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


def run_render(args) -> int:
    # command code, imported when the command runs (the cli's pattern: no command code at a module's top)
    from ..experiments.figures import write_episode_figures
    from ..experiments.rollout import run_episodes

    config = env_config(args)
    (episode,) = run_episodes(args.policy, args.scenario, 1, seed=args.seed, config=config, backend=args.backend,
                              storage=args.storage, arch=args.arch, record_maps=True, noise=noise(args))
    print(f"{args.policy} on {args.scenario}, seed {args.seed}: {episode.length} actions, volume "
          f"{episode.volume:.3f} m^3, height {episode.height:.4f} m, time {episode.time:.1f} s, reward "
          f"{episode.total_reward:.2f}, {'done' if episode.done else 'failed' if episode.failed else 'truncated'}")
    prefix = f"{Path(args.policy).stem}_{args.scenario}_seed{args.seed}"  # a checkpoint's file stem
    for path in write_episode_figures(episode, config, Path(args.out), prefix):
        print(f"figure: {path}")
    return 0


def run_collect(args) -> int:
    # command code, imported when the command runs (the cli's pattern: no command code at a module's top)
    from ..experiments.collect import collect_dataset

    config = env_config(args)
    path = collect_dataset(args.policy, args.scenario, args.episodes, seed=args.seed, config=config,
                           backend=args.backend, storage=args.storage, arch=args.arch, num_envs=args.num_envs,
                           out=args.out, progress=True, label=args.label, noise=noise(args))
    data = load_dataset(path, config)
    print(f"dataset: {path}: {data.episodes()} episodes, {len(data)} steps "
          f"({int(data.episode_done.sum())} done, {int(data.episode_failed.sum())} failed, "
          f"{int(data.episode_truncated.sum())} truncated)")
    return 0


def add(sub) -> None:
    """The parsers of this module's commands, on ``sub`` (``main``'s subparsers)."""
    # command code, imported when main builds the parsers (the cli's pattern: no command code at a module's top)
    from ..experiments.evaluate import METRICS

    ev = sub.add_parser("evaluate", help="every policy on every scenario over the same seeded episodes; print the "
                                         "table, write JSON, CSV and figures")
    ev.add_argument("--policy", nargs="+", type=policy_arg, default=list(POLICIES),
                    help=f"names from {NAMES} or checkpoint files")
    ev.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=PAPER)
    ev.add_argument("--episodes", type=positive_int, default=50, help="episodes per policy and scenario (default 50)")
    ev.add_argument("--seed", type=int, default=0, help="episode k is reset with seed + k (default 0)")
    ev.add_argument("--json", help="write the table and its meta as JSON to this file")
    ev.add_argument("--csv", help="write the table as CSV (policy, scenario, metric, mean, std) to this file")
    ev.add_argument("--figures", help="write figures of episode 0 of every policy and scenario into this folder")
    ev.add_argument("--sample", action="store_true",
                    help="network policies draw their actions from their heads (the stochastic policy PPO "
                         "trains), each episode from a generator seeded by its reset seed, instead of the argmax")
    run_options(ev)
    ray_flags(ev, "the episodes, in shards")
    noise_flags(ev, "run every episode")
    ev.set_defaults(run=run_evaluate, parser=ev)
    pair = sub.add_parser("paired", help="every policy of one or more evaluate --json files against a baseline, "
                                         "episode by episode: mean difference, its standard error, better / worse "
                                         "episodes and the sign test")
    pair.add_argument("files", nargs="+", metavar="FILE", help="agpnet evaluate --json files (pooled; say, one per "
                                                               "seed set)")
    pair.add_argument("--baseline", default="snp", help="the policy compared against (default snp)")
    pair.add_argument("--metric", choices=METRICS, default="reward", help="the metric compared (default reward)")
    pair.set_defaults(run=run_paired, parser=pair)
    render = sub.add_parser("render", help="run one episode and write its figures")
    render.add_argument("--policy", type=policy_arg, default="snp", help=f"a name from {NAMES} or a checkpoint file")
    render.add_argument("--scenario", choices=SCENARIOS, default="init")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--out", required=True, help="folder for the figures")
    run_options(render, num_envs=False)
    noise_flags(render, "run the episode (the figures show the true soil and path)")
    render.set_defaults(run=run_render, parser=render)
    collect = sub.add_parser("collect", help="run a policy (the SnP expert) and write its episodes as a dataset")
    collect.add_argument("--policy", type=policy_arg, default="snp",
                         help=f"the acting policy: a name from {NAMES} or a checkpoint file (default snp)")
    collect.add_argument("--label", type=policy_arg, default=None,
                         help="record this policy's actions (the expert's, e.g. snp) on the states --policy "
                              "visits: DAgger's aggregation step (default: --policy's own actions)")
    collect.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=PAPER)
    collect.add_argument("--episodes", type=positive_int, default=150, help="episodes per scenario (default 150)")
    collect.add_argument("--seed", type=int, default=0)
    collect.add_argument("--out", required=True, help="dataset file (.npz) to write")
    run_options(collect)
    noise_flags(collect, "run the episodes (the dataset holds the noisy observations)")
    collect.set_defaults(run=run_collect, parser=collect)
