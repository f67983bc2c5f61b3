"""``agpnet train``: a learner into a run folder."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..ray_cluster import connect
from .options import config_flags, noise, noise_flags, one_or_tuple, positive_int


def run(args) -> int:
    # command code (policies.train loads torch), imported when the command runs (the cli's pattern)
    from ..policies.train import TrainConfig, check_config, train

    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if f.name != "noise"}
    for name in ("dataset", "scenario"):
        fields[name] = one_or_tuple(fields[name])
    config = TrainConfig(**fields, noise=noise(args))
    try:
        prepared = check_config(config, args.resume)
    except ValueError as err:
        args.parser.error(str(err))
    if args.ray is not None and config.workers is None:
        args.parser.error("--ray needs --workers")
    if config.workers is not None:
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


def add(sub) -> None:
    """The parsers of this module's commands, on ``sub`` (``main``'s subparsers)."""
    # command code (policies.train loads torch), imported when main builds the parsers (the cli's pattern)
    from ..policies.train import TrainConfig

    tr = sub.add_parser("train", help="train a learner (bc, rl, their hybrids) into a run folder: TensorBoard logs, "
                                      "checkpoints, --resume")
    config_flags(tr, TrainConfig, [f.name for f in dataclasses.fields(TrainConfig) if f.name != "noise"])
    tr.add_argument("--ray", default=None, metavar="ADDRESS",
                    help="with --workers: the Ray cluster, 'auto' (the default) a local one sized to this machine, "
                         "HOST:PORT a running one (docs/distributed.md)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its training state")
    tr.add_argument("--stop-after", type=positive_int, default=None,
                    help="stop (with a checkpoint) once the update counter reaches this; --resume continues")
    noise_flags(tr, "rl*: train in envs")
    tr.set_defaults(run=run, parser=tr)
