"""``agpnet reproduce table|ablations|noise``: the paper's runs and tables end to end."""

from __future__ import annotations

from ..env.scenarios import SCENARIOS
from ..kernels import STORAGES
from ..kernels.runtime import ARCHS
from ..sim import BACKENDS
from .options import (PAPER, check_ray, config_flags, evaluation_flags, noise, noise_flags, noise_level,
                      one_or_tuple, positive_int, ray_flags)


def run(args) -> int:
    # command code, imported when the command runs (the cli's pattern: no command code at a module's top)
    from ..experiments import reproduce
    from ..experiments.distributed import Cluster

    if args.reproduce == "noise":
        options = {f: getattr(args, f) for f in ("backend", "storage", "arch", "seed")}
        if args.lr is not None:
            options["lr"] = args.lr
        try:
            plan = reproduce.plan_noise(args.out, noise=noise(args, reproduce.NOISE), levels=args.levels,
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
                                             "lambda_sigma", "outside_mask", "bc_coef")}
    options["scenario"] = one_or_tuple(args.scenario_train)
    common = dict(scenarios=args.scenario, episodes=args.episodes, seed_eval=args.seed_eval,
                  dataset_episodes=args.dataset_episodes, bc_steps=args.bc_steps, rl_steps=args.rl_steps,
                  options=options, warm_start=args.warm_start, noise=noise(args), warm_lr=args.warm_lr)
    try:
        if args.reproduce == "table":
            plan = reproduce.plan_table(args.out, algos=args.algos, dataset=args.dataset, **common)
        else:
            plan = reproduce.plan_ablations(args.out, algo=args.algo, tables=args.tables, **common)
    except ValueError as err:
        args.parser.error(str(err))
    if args.train_cpus is not None and args.ray is None:
        args.parser.error("--train-cpus needs --ray")
    check_ray(args)
    cluster = None
    if args.ray is not None:
        cluster = Cluster(args.ray, args.workers, args.train_cpus)
    run = reproduce.run_table if args.reproduce == "table" else reproduce.run_ablations
    report = run(plan, progress=True, cluster=cluster)
    print(report.markdown)
    for path in report.paths:
        print(f"wrote: {path}")
    return 0


def add(sub) -> None:
    """The parsers of this module's commands, on ``sub`` (``main``'s subparsers)."""
    # command code (policies.train loads torch), imported when main builds the parsers (the cli's pattern)
    from ..experiments.reproduce import (BC_STEPS, DAGGER_EPISODES, EXPERT_EPISODES, FINETUNE_LR, FINETUNE_STEPS, NOISE,
                                         NOISE_EPISODES, NOISE_LEVELS, RL_STEPS, TABLES)
    from ..policies.train import TrainConfig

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
        evaluation_flags(p, PAPER, episodes, "policy and scenario", ", apart from the expert data")
        p.add_argument("--dataset-episodes", type=positive_int, default=dataset_episodes,
                       help=f"SnP episodes per scenario of the expert data collected (default {dataset_episodes})")
        p.add_argument("--bc-steps", type=positive_int, default=BC_STEPS,
                       help=f"bc, bc+cl: gradient steps (default {BC_STEPS})")
        p.add_argument("--rl-steps", type=positive_int, default=RL_STEPS, help=f"rl*: env steps (default {RL_STEPS})")
        config_flags(p, TrainConfig, ("num_envs", "num_steps", "num_minibatches", "update_epochs", "seed",
                                       "policy_net", "value_net", "lambda_sigma", "outside_mask", "backend",
                                       "storage", "arch", "max_actions", "bc_coef"))
        p.add_argument("--scenario-train", choices=SCENARIOS, nargs="+", default=["random"],
                       help="rl: training scenario, or several to train on together (env i plays the (i mod n)-th; "
                            "default random)")
        p.add_argument("--warm-start", action="store_true",
                       help="start the rl algos with bc from a bc run (--bc-steps on the same data, group norm) "
                            "instead of from scratch (the paper's)")
        p.add_argument("--warm-lr", type=float, default=None,
                       help="with --warm-start: the learning rate at which the rl algos with bc fine-tune the bc "
                            "run (default: rl's, 2.5e-4)")
        noise_flags(p, "collect the expert data, train the rl algos and evaluate")
        ray_flags(p, "the datasets, the training runs (tasks of --train-cpus CPUs) and the evaluations")
        p.add_argument("--train-cpus", type=positive_int, default=None,
                       help="with --ray: CPUs (and torch and Taichi threads) of each training run's task (default: "
                            "this machine's torch threads, as a local run; the checkpoints equal the local ones "
                            "only at the same thread count)")
        p.set_defaults(run=run, parser=p)
    rep_noise = rep_sub.add_parser(
        "noise", help="the uncertainty study: SnP, the shipped policy and the shipped policy fine-tuned by DAgger "
                      "under noise, each evaluated with and without it; writes noise.md/.json/.csv and noise.png "
                      "(reward against the noise level)")
    rep_noise.add_argument("--out", required=True, help="folder for the DAgger data, the run, the evaluations and "
                                                        "the tables")
    noise_flags(rep_noise, "the study's noise (level 1); collect the DAgger data and evaluate",
                 default=f"{NOISE.pose_sigma_xy:g} {NOISE.pose_sigma_yaw_deg:g} and {NOISE.height_sigma:g} "
                         f"{NOISE.hole_rate:g}; giving one flag sets the other to none")
    rep_noise.add_argument("--levels", nargs="+", type=noise_level, default=list(NOISE_LEVELS),
                           help=f"noise levels of the figure, multiples of the study's noise (default "
                                f"{' '.join(f'{v:g}' for v in NOISE_LEVELS)}; 0 and 1 are always run)")
    evaluation_flags(rep_noise, PAPER, NOISE_EPISODES, "policy, scenario and level")
    rep_noise.add_argument("--dagger-episodes", type=positive_int, default=DAGGER_EPISODES,
                           help=f"episodes per scenario the shipped policy drives under the noise, labelled by SnP "
                                f"from the true state (default {DAGGER_EPISODES})")
    rep_noise.add_argument("--expert-episodes", type=positive_int, default=EXPERT_EPISODES,
                           help=f"SnP's clean episodes per scenario, aggregated with them (default {EXPERT_EPISODES})")
    rep_noise.add_argument("--finetune-steps", type=positive_int, default=FINETUNE_STEPS,
                           help=f"bc gradient steps from the shipped net's weights (default {FINETUNE_STEPS})")
    rep_noise.add_argument("--lr", type=float, default=None,
                           help=f"the fine-tuning's learning rate (default {FINETUNE_LR:g})")
    rep_noise.add_argument("--seed", type=int, default=0, help="the fine-tuning's seed (default 0)")
    rep_noise.add_argument("--backend", choices=BACKENDS, default="taichi", help="soil simulator (default taichi)")
    rep_noise.add_argument("--storage", choices=STORAGES, default="ndarray", help="height grids (default ndarray)")
    rep_noise.add_argument("--arch", choices=ARCHS, default="auto")
    rep_noise.set_defaults(run=run, parser=rep_noise)
