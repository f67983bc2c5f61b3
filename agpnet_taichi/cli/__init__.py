"""The ``agpnet`` command line: one module per group of commands, each with its commands' functions and an
``add(sub)`` that declares their parsers; the shared flags in ``options``."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import demo, evaluate, fidelity, hardware, reproduce, train

COMMANDS = (demo, evaluate, train, reproduce, hardware, fidelity)
"""The modules whose ``add`` declares the commands, in the order ``agpnet --help`` lists them."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="agpnet", description="Autonomous grading simulator and learners.")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in COMMANDS:
        module.add(sub)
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


__all__ = ["COMMANDS", "main"]
