"""The flags and argument types the ``agpnet`` commands share."""

from __future__ import annotations

import argparse
import dataclasses
import math

from ..env import EnvConfig
from ..env.scenarios import SCENARIOS
from ..env.uncertainty import NO_NOISE, NoiseConfig
from ..kernels import STORAGES
from ..kernels.runtime import ARCHS
from ..policies import NAMES, is_checkpoint_path
from ..ray_cluster import connect
from ..sim import BACKENDS

PAPER = ["init", "continuous", "edge"]
"""The paper's scenarios: the default of the commands that take several."""


def env_config(args):
    """The default ``EnvConfig``, with ``--max-actions`` where given."""
    config = EnvConfig()
    return config if args.max_actions is None else dataclasses.replace(config, max_actions=args.max_actions)


def noise(args, default=None):
    """The ``NoiseConfig`` of ``--pose-noise`` and ``--height-noise`` (each level already checked by
    ``noise_level``; here the hole rate's range), or ``default`` where neither was given (None: no noise); a bad
    value stops with the parser's error, naming the flag, before anything runs."""
    pose, height = getattr(args, "pose_noise", None), getattr(args, "height_noise", None)
    if pose is None and height is None:
        return NO_NOISE if default is None else default
    try:
        return NoiseConfig(*(pose or (0.0, 0.0)), *(height or (0.0, 0.0)))
    except ValueError as err:
        args.parser.error(str(err))


def ray_flags(parser, what: str) -> None:
    """--ray [ADDRESS] and --workers N (``distributed``)."""
    parser.add_argument("--ray", nargs="?", const="auto", default=None, metavar="ADDRESS",
                        help=f"run {what} on Ray: 'auto' (the default when given alone) starts a local cluster "
                             "sized to this machine, HOST:PORT joins a running one (docs/distributed.md; needs "
                             "the distributed extra)")
    parser.add_argument("--workers", type=positive_int, default=None,
                        help="with --ray: shards (tasks of one CPU each) per policy and scenario (default: the "
                             "cluster's CPUs)")


def check_ray(args) -> None:
    """--workers only with --ray; --ray's address, Ray itself and the cluster joined (``ray_cluster.connect``), or
    the parser's error, before anything runs."""
    if args.ray is None:
        if args.workers is not None:
            args.parser.error("--workers needs --ray")
        return
    try:
        connect(args.ray)
    except (ValueError, RuntimeError) as err:
        args.parser.error(f"--ray: {err}")


def evaluation_flags(parser, scenarios, episodes: int, per: str, seeds_note: str = "") -> None:
    """--scenario, --episodes and --seed-eval of the reproduce commands."""
    # command code, imported when main builds the parsers (the cli's pattern: no command code at a module's top)
    from ..experiments.reproduce import SEED_EVAL

    parser.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=scenarios,
                        help=f"evaluation scenarios (default {' '.join(scenarios)})")
    parser.add_argument("--episodes", type=positive_int, default=episodes,
                        help=f"evaluation episodes per {per} (default {episodes})")
    parser.add_argument("--seed-eval", type=int, default=SEED_EVAL,
                        help=f"evaluation episode k is reset with this + k (default {SEED_EVAL}{seeds_note})")


def one_or_tuple(values):
    """A nargs="+" flag's list as a TrainConfig field takes it: one value as itself, several as a tuple (anything
    else, e.g. None, as it is)."""
    if isinstance(values, list):
        return values[0] if len(values) == 1 else tuple(values)
    return values


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return value


def noise_level(text: str) -> float:
    """A noise level: a finite number >= 0 (argparse names the flag in its error)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def noise_flags(parser, what: str, default: str = "none") -> None:
    """``--pose-noise SIGMA_XY SIGMA_YAW_DEG`` and ``--height-noise SIGMA HOLE_RATE`` (``uncertainty.NoiseConfig``)."""
    parser.add_argument("--pose-noise", nargs=2, type=noise_level, metavar=("SIGMA_XY", "SIGMA_YAW_DEG"),
                        help=f"{what} under localization noise: the believed pose off by Gaussian errors of SIGMA_XY "
                             f"m (x and y) and SIGMA_YAW_DEG degrees, drawn anew for every observation (the view "
                             f"and the action's pixels at the believed pose, the legs at the true one; default "
                             f"{default})")
    parser.add_argument("--height-noise", nargs=2, type=noise_level, metavar=("SIGMA", "HOLE_RATE"),
                        help=f"{what} under depth-camera noise: Gaussian noise of SIGMA m on the observed dH and a "
                             f"share HOLE_RATE in [0, 1) of its pixels without a reading (default {default})")


def config_flags(parser, cls, names) -> None:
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
        kind = positive_int if meta.get("kind") == "positive" else meta.get("type", type(given))
        if kind is not type(None) and kind is not str:  # strings need no conversion
            kwargs["type"] = kind
        parser.add_argument(flag, help=meta["help"] + default_text, **kwargs)


def policy_arg(text: str) -> str:
    """A policy name or the path of a checkpoint file (``make_policy`` reads the checkpoint itself)."""
    if text not in NAMES and not is_checkpoint_path(text):
        raise argparse.ArgumentTypeError(f"must be one of {NAMES} or the path of a checkpoint file, got {text!r}")
    return text


def run_options(parser, num_envs: bool = True) -> None:
    """The simulator options the evaluate, render and collect commands share."""
    parser.add_argument("--backend", choices=BACKENDS, default="taichi", help="soil simulator (default taichi)")
    parser.add_argument("--storage", choices=STORAGES, default="ndarray", help="height grids (default ndarray)")
    parser.add_argument("--arch", choices=ARCHS, default="auto")
    if num_envs:
        parser.add_argument("--num-envs", type=positive_int, default=None,
                            help="sites stepped together (default min(episodes, 16))")
    parser.add_argument("--max-actions", type=positive_int, default=None,
                        help="truncate episodes after this many actions (default: EnvConfig's)")
