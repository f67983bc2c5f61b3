"""``agpnet demo``, ``pushes`` and ``info``: the set-up demo, the soil core's demo, the version."""

from __future__ import annotations

from pathlib import Path

from .. import __version__
from ..kernels import runtime
from ..kernels.runtime import ARCHS
from ..sim import BACKENDS
from .options import positive_int


def run_demo(args) -> int:
    # command code, imported when the command runs (the cli's pattern: no command code at a module's top)
    from ..experiments.demo import GRADING_SCENARIO, run_grading_demo
    from ..experiments.evaluate import to_markdown

    demo = run_grading_demo(Path(args.out), episodes=args.episodes, seed=args.seed, backend=args.backend,
                            arch=args.arch, max_actions=args.max_actions, progress=True)
    print(to_markdown(demo.evaluation))
    episode = demo.evaluation.episodes["snp"][GRADING_SCENARIO][0]
    state = "done" if episode.done else "failed" if episode.failed else "truncated"
    print(f"\nsnp on {GRADING_SCENARIO}, episode 0 (seed {episode.seed}): {episode.length} actions, {state}")
    for path in demo.figures:
        print(f"figure: {path}")
    return 0


def run_pushes(args) -> int:
    # command code, imported when the command runs (the cli's pattern: no command code at a module's top)
    from ..experiments.demo import format_table, run_pushes

    results = run_pushes(Path(args.out), size=args.size, piles=args.piles, seed=args.seed, arch=args.arch)
    print(format_table(results))
    print(f"figure: {args.out}")
    return 0


def run_info(args) -> int:
    print(f"agpnet-taichi {__version__}; Taichi arch for arch={args.arch!r}: {runtime.resolve_arch(args.arch)}")
    return 0


def add(sub) -> None:
    """The parsers of this module's commands, on ``sub`` (``main``'s subparsers)."""
    demo = sub.add_parser("demo", help="SnP (and the random policy) grading seeded Init sites: print the metrics "
                                       "table, write the figures of SnP's episode 0")
    demo.add_argument("--out", default="agpnet_demo", help="folder for the figures (default: agpnet_demo/)")
    demo.add_argument("--episodes", type=positive_int, default=2, help="episodes per policy (default 2)")
    demo.add_argument("--seed", type=int, default=0, help="episode k is reset with seed + k (default 0)")
    demo.add_argument("--arch", choices=ARCHS, default="auto")
    demo.add_argument("--backend", choices=BACKENDS, default="taichi", help="soil simulator (default taichi)")
    demo.add_argument("--max-actions", type=positive_int, default=None,
                      help="truncate episodes after this many actions (default: EnvConfig's)")
    demo.set_defaults(run=run_demo)
    pushes = sub.add_parser("pushes", help="push seeded Gaussian piles in both backends; print figures, write a PNG")
    pushes.add_argument("--out", default="agpnet_demo.png", help="PNG to write (default: agpnet_demo.png)")
    pushes.add_argument("--size", type=positive_int, default=128, help="site size in 5 cm cells (default 128)")
    pushes.add_argument("--piles", type=positive_int, default=3, help="number of piles (default 3)")
    pushes.add_argument("--seed", type=int, default=0)
    pushes.add_argument("--arch", choices=ARCHS, default="auto")
    pushes.set_defaults(run=run_pushes)
    info = sub.add_parser("info", help="version and the Taichi architecture that would be used")
    info.add_argument("--arch", choices=ARCHS, default="auto")
    info.set_defaults(run=run_info)
