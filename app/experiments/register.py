"""Pairwise registration from files: load two clouds, register, write a result folder.

``run_registration(src, tgt, method, out_dir, init_path=None, seed=0)`` is what
``flockmap register`` calls. It writes, each file atomically (``result.json`` last, so its presence
means the folder is complete):

* ``T_target_source.txt``: the 4x4 estimate (``np.savetxt``), mapping source points into the target frame;
* ``aligned.ply``: the source cloud moved into the target frame by that estimate;
* ``convergence.png``: the swarm's global-best objective per iteration (log scale), or a note for
  methods that keep no iterative history;
* ``before_after.png``: source and target at the initial pose (left) and after registration (right);
* ``result.json``: method, fitness, inlier RMSE, wall time of the registration call, iterations,
  convergence, reason, seed, the fine voxel (``voxel_m``, and whether it was ``auto``), input
  paths and ``T_target_source``.

``voxel`` (metres) is the data's resolution, the finest scale of the coarse-to-fine refinement;
None picks it from the point spacing (:func:`flockmap.registration.registrars.auto_voxel`); the
registration runs with :func:`~flockmap.registration.registrars.sensor_params`.

A registration that did not converge still writes every file, with ``"converged": false`` and
the reason; the caller decides how loudly to say so. Unusable inputs (missing, empty, NaN, too
few points, all points in one spot, a bad ``--init`` matrix) raise a one-line
:class:`FlockmapError` naming the file.
"""

from __future__ import annotations

import logging
import time
import warnings
from pathlib import Path

import numpy as np

from flockmap.io.atomic import atomic_path, atomic_write_figure, atomic_write_json, finite_or_none
from flockmap.geometry import se3
from flockmap.io.clouds import read_points, write_points_ply
from flockmap.errors import CloudFileError, FlockmapError
from flockmap.registration.errors import RegistrationError
from flockmap.registration.registrars import METHODS, RegistrationParams, diagonal, register, sensor_params
from flockmap.registration.result import RegistrationResult

log = logging.getLogger(__name__)

MIN_POINTS = 10  # registrars refuse fewer
INIT_UNUSED = ("ransac", "fgr")  # global feature matching: the initial guess plays no part
OUTPUT_FILES = ("T_target_source.txt", "aligned.ply", "convergence.png", "before_after.png", "result.json")
_RIGID_ATOL = 1e-4  # accepts hand-typed matrices (4 decimals); the rotation is then re-orthonormalised
_RENDER_MAX_POINTS = 200_000  # per cloud in before_after.png


class InitMatrixError(FlockmapError):
    """The ``--init`` file is missing, not a numeric 4x4 matrix, or not a rigid transform."""


def read_init(path: str | Path) -> np.ndarray:
    """A 4x4 rigid ``T_target_source`` from a text file (whitespace-separated, ``#`` comments)."""
    path = Path(path)
    if not path.is_file():
        raise InitMatrixError(f"{path}: no such file" if not path.exists() else f"{path}: not a regular file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns on an empty file; we say so below
            T = np.loadtxt(path, dtype=np.float64, comments="#", ndmin=2)
    except (ValueError, UnicodeDecodeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InitMatrixError(f"{path}: not a numeric 4x4 text matrix ({first})") from None
    except OSError as exc:
        raise InitMatrixError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if T.shape != (4, 4):
        raise InitMatrixError(f"{path}: need a 4x4 matrix (4 lines of 4 numbers), got shape {T.shape[0]}x{T.shape[1]}"
                              if T.size else f"{path}: empty file, need a 4x4 matrix")
    if not np.all(np.isfinite(T)):
        raise InitMatrixError(f"{path}: the matrix holds NaN or inf values")
    if not se3.is_rigid(T, atol=_RIGID_ATOL):
        raise InitMatrixError(f"{path}: not a rigid transform (the rotation block must be orthonormal with "
                              "determinant +1 and the last row 0 0 0 1)")
    T = T.copy()
    u, _, vt = np.linalg.svd(T[:3, :3])  # nearest rotation: removes the rounding of a typed matrix
    T[:3, :3] = u @ vt
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def load_cloud(path: str | Path) -> np.ndarray:
    """Nx3 points from any cloud format ``read_points`` knows, checked to be registrable."""
    points, _ = read_points(path)
    if len(points) < MIN_POINTS:
        raise CloudFileError(f"{path}: only {len(points)} points; registration needs at least {MIN_POINTS}")
    if not diagonal(points) > 0.0:
        raise CloudFileError(f"{path}: all {len(points)} points coincide (zero extent); nothing to register")
    return points


def run_registration(src_path: str | Path, tgt_path: str | Path, method: str, out_dir: str | Path,
                     init_path: str | Path | None = None, seed: int = 0,
                     params: RegistrationParams | None = None, voxel: float | None = None) -> dict:
    """Register ``src_path`` onto ``tgt_path`` with ``method`` and write the result folder.

    Returns the ``result.json`` content. ``time_s`` is the wall time of the ``register`` call alone
    (each method's own preprocessing included; file reading and writing excluded).
    """
    if method not in METHODS:
        raise RegistrationError(f"unknown registration method {method!r} (choose {', '.join(METHODS)})")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise RegistrationError(f"the seed must be a non-negative integer, got {seed!r}")
    if voxel is not None and not (np.isfinite(voxel) and voxel > 0):
        raise RegistrationError(f"the voxel must be a finite length > 0 in metres, got {voxel!r}")
    src_path, tgt_path, out_dir = Path(src_path), Path(tgt_path), Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise FlockmapError(f"{out_dir}: exists and is not a directory")
    T_init = read_init(init_path) if init_path is not None else None
    source = load_cloud(src_path)
    target = load_cloud(tgt_path)

    import open3d as o3d

    auto = voxel is None
    params = sensor_params(source, target, voxel, params or RegistrationParams())

    # Open3D prints its own warnings ("too few correspondences") straight to the terminal; the
    # result says whether registration failed, so keep them for -v only.
    verbosity = o3d.utility.VerbosityLevel.Warning if log.isEnabledFor(logging.DEBUG) else o3d.utility.VerbosityLevel.Error
    with o3d.utility.VerbosityContextManager(verbosity):
        t0 = time.perf_counter()
        try:
            result = register(method, source, target, params, T_init=T_init, seed=seed)
        except RegistrationError as exc:
            raise RegistrationError(f"{src_path} onto {tgt_path}: {exc}") from None
        time_s = time.perf_counter() - t0
    log.debug("%s: %.3f s, fitness %.3f, converged %s", method, time_s, result.fitness, result.converged)

    T = np.asarray(result.T_target_source, dtype=np.float64)
    summary = {
        "method": method,
        "fitness": finite_or_none(result.fitness),
        "inlier_rmse": finite_or_none(result.inlier_rmse),
        "time_s": time_s,
        "iterations": int(result.iterations),
        "converged": bool(result.converged),
        "reason": result.reason,
        "seed": int(seed),
        "voxel_m": params.voxel,
        "voxel_auto": auto,
        "source": str(src_path),
        "target": str(tgt_path),
        "T_target_source": T.tolist(),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "result.json").unlink(missing_ok=True)  # a stale one would vouch for a half-rewritten folder
    with atomic_path(out_dir / "T_target_source.txt", suffix=".txt") as tmp:
        np.savetxt(tmp, T, fmt="%.17g")
    aligned = se3.transform_points(T, source)
    write_points_ply(out_dir / "aligned.ply", aligned)
    plot_convergence(result, method, out_dir / "convergence.png")
    initial = source if T_init is None else se3.transform_points(T_init, source)
    render_before_after(target, initial, aligned, out_dir / "before_after.png", method, result)
    atomic_write_json(out_dir / "result.json", summary)
    return summary



def plot_convergence(result: RegistrationResult, method: str, out_png: str | Path) -> Path:
    """The swarm's global-best objective per iteration on a log axis, or a note without history."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.5), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    history = np.asarray(result.history, dtype=np.float64)
    history = history[np.isfinite(history)]
    if history.size:
        positive = history[history > 0]
        floor = positive.min() * 0.1 if positive.size else 1e-12
        shown = np.maximum(history, floor)  # a perfect 0 cannot sit on a log axis
        ax.plot(np.arange(len(shown)), shown, color="tab:blue", lw=1.8, marker="o", ms=2.5)
        ax.set_yscale("log")
        ax.set_xlabel("iteration (0 = initial swarm)")
        ax.set_ylabel("global-best truncated MSE [m$^2$]")
        ax.set_title(f"{method}: swarm convergence ({result.iterations} iterations)")
        if method == "pso-icp":
            ax.text(0.98, 0.95, f"then ICP: fitness {result.fitness:.2f}, RMSE {result.inlier_rmse:.3g} m",
                    transform=ax.transAxes, ha="right", va="top", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    else:
        ax.text(0.5, 0.5, f"no iterative history for {method}", transform=ax.transAxes, ha="center",
                va="center", fontsize=13)
        ax.set_axis_off()
    atomic_write_figure(fig, out_png)
    return Path(out_png)


def render_before_after(target: np.ndarray, source_initial: np.ndarray, source_aligned: np.ndarray,
                        out_png: str | Path, method: str, result: RegistrationResult,
                        size: tuple[int, int] = (1600, 800), point_size: float = 3.0) -> Path:
    """Two views with one camera: source (red) + target (blue) at the initial pose; aligned source
    (green) + target (blue)."""
    from flockmap.export.render import offscreen_plotter, save_screenshot

    pv, plotter = offscreen_plotter(size, shape=(1, 2))
    tgt, ini, ali = (_thin(p) for p in (target, source_initial, source_aligned))
    panels = [
        ((ini, "red"), "before: source (red) at the initial pose, target (blue)"),
        ((ali, "green"), f"after {method}: aligned source (green), target (blue)"
                         + ("" if result.converged else "  [NOT CONVERGED]")),
    ]
    for col, ((moving, color), title) in enumerate(panels):
        plotter.subplot(0, col)
        plotter.set_background("white")
        plotter.add_mesh(pv.PolyData(tgt), color="blue", point_size=point_size, render_points_as_spheres=False)
        plotter.add_mesh(pv.PolyData(moving), color=color, point_size=point_size, render_points_as_spheres=False)
        plotter.add_text(title, font_size=10, color="black")
    everything = np.vstack([target, source_initial, source_aligned])
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    center = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
    direction = np.array([-0.75, -1.0, 0.95]) / np.linalg.norm([-0.75, -1.0, 0.95])
    distance = 1.05 * radius / np.sin(np.radians(15.0))  # the bounding sphere fits a 30 deg view (square panels)
    plotter.subplot(0, 0)
    plotter.camera_position = [tuple(center + distance * direction), tuple(center), (0.0, 0.0, 1.0)]
    plotter.link_views()  # one camera for both panels
    # the clipping range must hold the right panel's actors too, not only the left's
    plotter.renderer.camera.clipping_range = (max(distance - 1.5 * radius, 1e-3 * distance), distance + 1.5 * radius)
    return save_screenshot(plotter, out_png)


def _thin(points: np.ndarray) -> np.ndarray:
    step = max(1, int(np.ceil(len(points) / _RENDER_MAX_POINTS)))
    return np.ascontiguousarray(points[::step], dtype=np.float32)
