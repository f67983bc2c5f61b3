"""``agpnet fidelity``: the Taichi simulator against the light one, or the physics suite."""

from __future__ import annotations

import json
from pathlib import Path

from ..env.scenarios import SCENARIOS
from ..io import atomic_write
from ..kernels.runtime import ARCHS
from ..policies import NAMES
from .options import PAPER, env_config, policy_arg, positive_int


def run(args) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        args.parser.error(f"--out must be a folder (or not exist yet), got the file {args.out}")
    if args.physics:
        # command code, imported when (and as far as) the command runs (the cli's pattern)
        from ..experiments.physics_suite import physics_json, physics_markdown, physics_report

        report = physics_report(arch=args.arch, shared=None if args.shared is None else Path(args.shared))
        text = physics_markdown(report)
        print(text)
        data = physics_json(report)
        for name, body in (("physics.md", text + "\n"), ("physics.json", data)):
            path = atomic_write(out / name, lambda tmp, body=body: Path(tmp).write_text(body, encoding="utf-8"))
            print(f"wrote: {path}")
        return 0
    config = env_config(args)
    if args.sweep:
        # command code, as above
        from ..experiments.physics_suite import sensitivity_markdown, sensitivity_sweep

        sweep = sensitivity_sweep(episodes=args.episodes, scenario=args.scenario[0], seed=args.seed, arch=args.arch,
                                  config=config)
        text = sensitivity_markdown(sweep)
        print(text)
        for name, body in (("sweep.md", text + "\n"), ("sweep.json", json.dumps(sweep, indent=2) + "\n")):
            path = atomic_write(out / name, lambda tmp, body=body: Path(tmp).write_text(body, encoding="utf-8"))
            print(f"wrote: {path}")
        return 0
    # command code, as above (experiments.fidelity loads cv2 through the hardware package)
    from ..experiments.fidelity import fidelity_report, to_markdown, write_report

    try:
        report = fidelity_report(args.policy, args.scenario, args.episodes, seed=args.seed, config=config,
                                 arch=args.arch, reverse=not args.no_reverse)
    except ValueError as err:
        args.parser.error(str(err))
    print(to_markdown(report))
    for path in write_report(report, config, out):
        print(f"wrote: {path}")
    return 0


def add(sub) -> None:
    """The parsers of this module's commands, on ``sub`` (``main``'s subparsers)."""
    fid = sub.add_parser("fidelity", help="the Taichi simulator against the light one: the same seeded actions "
                                          "replayed on both (height RMSE, volume left, time per action per step), "
                                          "each policy's metrics on each and whether their ranking changes; "
                                          "--physics: the physical validation suite instead")
    fid.add_argument("--policy", nargs="+", type=policy_arg, default=["snp", "agpnet"],
                     help=f"names from {NAMES} or checkpoint files (default snp agpnet)")
    fid.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=PAPER)
    fid.add_argument("--episodes", type=positive_int, default=5, help="episodes per policy and scenario (default 5)")
    fid.add_argument("--seed", type=int, default=0, help="episode k is reset with seed + k (default 0)")
    fid.add_argument("--out", default="agpnet_fidelity", help="folder for fidelity.md, fidelity.json and the "
                                                              "figures (default: agpnet_fidelity/)")
    fid.add_argument("--arch", choices=ARCHS, default="auto")
    fid.add_argument("--max-actions", type=positive_int, default=None,
                     help="truncate episodes after this many actions (default: EnvConfig's)")
    fid.add_argument("--no-reverse", action="store_true",
                     help="skip replaying the light episodes' actions on taichi")
    fid.add_argument("--physics", action="store_true",
                     help="run the physical validation suite (agpnet_taichi.experiments.physics_suite) instead; writes "
                          "physics.md and physics.json into --out")
    fid.add_argument("--shared", default=None, help="--physics: the shared data folder (default: the suite's)")
    fid.add_argument("--sweep", action="store_true",
                     help="instead: SnP's metrics while the repose angle, particle friction and blade capacity vary "
                          "one at a time (--episodes on the first --scenario, taichi); writes sweep.md and "
                          "sweep.json")
    fid.set_defaults(run=run, parser=fid)
