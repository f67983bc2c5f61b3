"""``agpnet compare``: a prototype session replayed in the simulator."""

from __future__ import annotations

from pathlib import Path

from ..kernels.runtime import ARCHS
from ..sim import BACKENDS


def run(args) -> int:
    # command code (the hardware package loads cv2), imported when the command runs (the cli's pattern)
    from ..hardware.compare import compare_session, to_markdown, write_report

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


def add(sub) -> None:
    """The parsers of this module's commands, on ``sub`` (``main``'s subparsers)."""
    cmp = sub.add_parser("compare", help="replay a prototype session in the simulator from its first measured height "
                                         "map; print height RMSE, MAE, bias, p95, volume, graded IoU and Chamfer per "
                                         "step and backend, write compare.json and compare.png (Fig. 1)")
    cmp.add_argument("session", help="session file (.npz, hardware.session)")
    cmp.add_argument("--backend", nargs="+", choices=BACKENDS, default=list(BACKENDS),
                     help="soil simulators to replay on (default: both)")
    cmp.add_argument("--arch", choices=ARCHS, default="cpu", help="Taichi architecture (default cpu)")
    cmp.add_argument("--out", default="agpnet_compare", help="folder for compare.json and compare.png "
                                                             "(default: agpnet_compare/)")
    cmp.set_defaults(run=run, parser=cmp)
