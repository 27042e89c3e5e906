"""``flockmap register SRC TGT --out DIR``: register one point cloud onto another."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import math

from flockmap.commands.common import seed

_METHODS = ["pso", "icp", "pso-icp", "ransac", "fgr"]

_EPILOG = """\
methods:
  pso-icp  global PSO search over all rotations, then point-to-plane ICP (default)
  pso      the PSO search alone (no refinement)
  icp      point-to-plane ICP from --init (identity without it): local, needs a close start
  ransac   RANSAC on FPFH features, then ICP
  fgr      Fast Global Registration on FPFH features, then ICP

outputs in DIR (each written atomically; result.json last):
  T_target_source.txt  4x4 matrix mapping source points into the target frame
  aligned.ply          the source cloud moved into the target frame
  result.json          method, fitness, inlier_rmse, time_s (the registration call alone),
                       iterations, converged, reason, seed, source, target, T_target_source
  convergence.png      the swarm's global-best objective per iteration (pso, pso-icp)
  before_after.png     source (red) and target (blue) at the initial pose; aligned source (green)

exit status:
  0  registered, and also when registration did NOT converge: then every file is still
     written, result.json has "converged": false and a "reason", and a warning line goes to
     stderr; check "converged" before trusting T_target_source.txt
  1  unusable input (missing/empty/NaN cloud, fewer than 10 points, bad --init matrix): one
     "flockmap: error:" line naming the file, nothing written
  2  bad command line

scale: the global stage (swarm, FPFH features, first ICP) works at 1/50 of the target's
diagonal; the answer is then refined coarse-to-fine (point-to-plane ICP, halving the voxel) down
to --voxel, and pso-icp ranks its candidates there. Without --voxel it is the clouds' point
spacing (median nearest-neighbour distance), kept within 1/300 to 1/50 of the diagonal: about
3 cm on an indoor RGB-D fragment, 4 mm on the bunny.

clouds: .ply .pcd .xyz .npy (Nx3 or Nx4) and KITTI .bin (float32 x y z intensity); --init is a
4x4 text matrix (np.savetxt layout) T_target_source; ransac and fgr do not use it."""


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("register", help="register a source cloud onto a target cloud (PSO, ICP, RANSAC, FGR)",
                              description=__doc__.splitlines()[0].replace("``", ""), epilog=_EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", metavar="SRC", type=Path, help="source cloud (moved onto the target)")
    p.add_argument("target", metavar="TGT", type=Path, help="target cloud (the fixed frame)")
    p.add_argument("--method", choices=_METHODS, default="pso-icp", help="registration method (default: pso-icp)")
    p.add_argument("--init", type=Path, default=None, metavar="T.txt",
                   help="initial guess T_target_source, a 4x4 text matrix (default: identity)")
    p.add_argument("--seed", type=seed, default=0,
                   help="random seed (swarm, sampling, Open3D's RANSAC/FGR), 0 to 2^31-1 (default: 0)")
    p.add_argument("--voxel", type=voxel_metres, default=None, metavar="METRES",
                   help="the data's resolution: the finest ICP voxel, where candidates are ranked "
                        "(default: from the point spacing, see below)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="results folder (created if needed)")
    p.set_defaults(func=run, results_folder=True)


def voxel_metres(text: str) -> float:
    """An argparse ``type``: a finite length > 0 in metres."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite length > 0 in metres, got {text}")
    return value


def run(args: argparse.Namespace) -> int:
    from flockmap.experiments.register import INIT_UNUSED, run_registration

    if args.init is not None and args.method in INIT_UNUSED:
        print(f"flockmap: warning: --init is not used by {args.method} (global feature matching); "
              "it only sets the 'before' view", file=sys.stderr)
    res = run_registration(args.source, args.target, args.method, args.out, init_path=args.init, seed=args.seed,
                           voxel=args.voxel)
    print(f"{res['method']}: fitness {res['fitness']:.3f}, inlier RMSE {_fmt(res['inlier_rmse'])} m, "
          f"voxel {res['voxel_m']:.4g} m, {res['time_s']:.2f} s, converged {str(res['converged']).lower()} -> {args.out}")
    if not res["converged"]:
        print(f"flockmap: warning: registration did not converge ({res['reason'] or 'no reason given'}); "
              f"{args.out / 'T_target_source.txt'} must not be trusted", file=sys.stderr)
    return 0



def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.4g}"
