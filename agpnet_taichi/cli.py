"""The ``agpnet`` command line."""

from __future__ import annotations

import argparse
from pathlib import Path


def _demo(args) -> int:
    from .demo import format_table, run_demo

    results = run_demo(Path(args.out), size=args.size, piles=args.piles, seed=args.seed, arch=args.arch)
    print(format_table(results))
    print(f"figure: {args.out}")
    return 0


def _info(args) -> int:
    from . import __version__
    from .kernels import runtime

    print(f"agpnet-taichi {__version__}; Taichi arch for arch={args.arch!r}: {runtime.resolve_arch(args.arch)}")
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    from .kernels.runtime import ARCHS

    parser = argparse.ArgumentParser(prog="agpnet", description="Autonomous grading simulator and learners.")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="push seeded Gaussian piles in both backends; print figures, write a PNG")
    demo.add_argument("--out", default="agpnet_demo.png", help="PNG to write (default: agpnet_demo.png)")
    demo.add_argument("--size", type=_positive_int, default=128, help="site size in 5 cm cells (default 128)")
    demo.add_argument("--piles", type=_positive_int, default=3, help="number of piles (default 3)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--arch", choices=ARCHS, default="auto")
    demo.set_defaults(run=_demo)
    info = sub.add_parser("info", help="version and the Taichi architecture that would be used")
    info.add_argument("--arch", choices=ARCHS, default="auto")
    info.set_defaults(run=_info)
    args = parser.parse_args(argv)
    if args.command == "demo" and args.size < 32:
        parser.error("--size must be at least 32 cells (the dozer needs room)")
    return args.run(args)


if __name__ == "__main__":
    raise SystemExit(main())
