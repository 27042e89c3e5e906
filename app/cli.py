"""flockmap's command line: a thin layer over library functions.

Each sub-command lives in ``flockmap/commands/<name>.py`` (folder ``app/commands/``) and exposes
``add_parser(subparsers)``, which registers its flags and sets ``func``.

Exit codes: 0 success; 1 an expected error (a :class:`FlockmapError`: bad input, a file, a setting),
printed as one line (``-v`` adds where it was raised); 2 a usage error (argparse); 70 an internal
error (any other exception: a bug), printed as one line saying so, with the traceback under ``-v``;
130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import traceback
from contextlib import nullcontext

from flockmap.errors import FlockmapError

EXIT_INTERNAL = 70  # sysexits' EX_SOFTWARE

COMMANDS = ["simulate", "inspect", "run", "compare", "evaluate", "render", "register", "demo", "experiment", "bench", "tune",
            "export-bag", "sweep", "occupancy"]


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
        importlib.import_module(f"flockmap.commands.{name.replace('-', '_')}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    previous_sigterm = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM cleans up as Ctrl-C does
    try:
        with _results_folder_of(args):
            return int(args.func(args) or 0)
    except FlockmapError as exc:
        if args.verbose:
            traceback.print_exc(file=sys.stderr)
        print(f"flockmap: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("flockmap: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the last line of defence: say it is a bug, not bad input
        if args.verbose:
            traceback.print_exc(file=sys.stderr)
            print(f"flockmap: internal error (a bug in flockmap): {type(exc).__name__}: {exc}", file=sys.stderr)
        else:
            print(f"flockmap: internal error (a bug in flockmap): {type(exc).__name__}: {exc} "
                  "(run with -v for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL
    finally:
        signal.signal(signal.SIGTERM, previous_sigterm)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


#: argument names that hold a command's inputs (an --out inside one of them is refused)
INPUTS = ("data", "source", "target", "reference")


def _results_folder_of(args: argparse.Namespace):
    """Commands that write a results folder declare it (``set_defaults(results_folder=True)``);
    it is checked before any work and swapped in whole at the end (:mod:`flockmap.io.results_folder`)."""
    if not getattr(args, "results_folder", False) or getattr(args, "out", None) is None:
        return nullcontext()
    from flockmap.io.results_folder import results_folder

    inputs = [getattr(args, name, None) for name in INPUTS]
    inputs = [p for v in inputs for p in (v if isinstance(v, list) else [v])]  # tune DATA1 DATA2 ...
    return results_folder(args.out, inputs, what=f"flockmap {args.command}")


if __name__ == "__main__":
    sys.exit(main())
