"""flockmap's command line: a thin layer over library functions.

Each sub-command lives in ``app/commands/<name>.py`` and exposes ``add_parser(subparsers)``,
which registers its flags and sets ``func``. Expected errors (``FlockmapError``) become one line
on stderr and exit code 1; argparse usage errors exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from flockmap.errors import FlockmapError

COMMANDS = ["simulate", "inspect", "run", "compare", "evaluate", "render", "register", "demo", "experiment", "bench", "tune"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flockmap",
        description="flockmap: LiDAR-inertial mapping on Open3D (EKF-fused ICP odometry, voxel maps, "
        "evo-exact evaluation, side-by-side comparison with kiss-icp).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"flockmap.commands.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return int(args.func(args) or 0)
    except FlockmapError as exc:
        print(f"flockmap: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("flockmap: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
