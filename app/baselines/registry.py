"""The comparison baselines by name: one table, one way to run any of them.

``compare``, ``experiment fig8`` and whatever else sets flockmap against other systems look them
up here: :func:`baseline_names` (every known one), :func:`installed_baselines` (those whose Python
package is installed), :func:`parse_baselines` (a ``--baselines`` list, checked: an unknown or a
missing one is one line naming the known ones or the ``pip install``), and :func:`run_baseline`.

Each runner takes a :class:`~flockmap.datasets.base.Dataset` and returns poses ``T_world_sensor``
(world = its first scan) with the busy time it spent registering (loading excluded), so every
system's frames/s is measured alike. ``max_range`` is the depth camera's range on RGB-D data
(every length of a LiDAR baseline's config scales with it); ``None`` on LiDAR data, where each
baseline runs with its own defaults. Frames with per-point times (``Frame.point_times``) hand them
to every baseline that can deskew with them.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field

from flockmap.errors import FlockmapError


class BaselineError(FlockmapError):
    """A baseline is unknown, not installed, or does not apply to the data."""


@dataclass(frozen=True)
class Baseline:
    name: str
    module: str  # the Python package it needs
    pip: str  # what to install
    description: str
    rgbd_refusal: str | None = None  # why it cannot run on depth-camera data, if it cannot


BASELINES: dict[str, Baseline] = {
    "kiss-icp": Baseline("kiss-icp", "kiss_icp", "kiss-icp",
                         "kiss-icp 1.x, LiDAR-only odometry, its default config (every length scaled on RGB-D)"),
    "kiss-slam": Baseline("kiss-slam", "kiss_slam", "kiss-slam",
                          "KISS-SLAM: kiss-icp local maps + MapClosures loop closure + pose graph, its default config",
                          rgbd_refusal="kiss-slam does not apply to depth-camera data: its MapClosures loop detector "
                                       "looks for loops in bird's-eye density images of a ground vehicle's LiDAR "
                                       "local maps"),
    "gicp": Baseline("gicp", "small_gicp", "small-gicp",
                     "plain small_gicp scan-to-map GICP odometry, constant-velocity guess, LiDAR only"),
}
#: what ``compare`` runs when ``--baselines`` is not given
DEFAULT_BASELINES: tuple[str, ...] = ("kiss-icp",)


@dataclass
class BaselineRun:
    """One baseline's run: its poses (``T_world_sensor``, timestamped), its busy time, and what it
    reports of itself (e.g. KISS-SLAM's closures)."""

    name: str
    trajectory: object  # flockmap.io.trajectory.Trajectory
    busy_s: float
    info: dict = field(default_factory=dict)


def baseline_names() -> tuple[str, ...]:
    """Every baseline flockmap knows, installed or not."""
    return tuple(BASELINES)


def is_installed(name: str) -> bool:
    return importlib.util.find_spec(BASELINES[name].module) is not None


def installed_baselines() -> tuple[str, ...]:
    return tuple(n for n in BASELINES if is_installed(n))


def check_baseline(name: str, rgbd: bool = False) -> None:
    """One line if ``name`` is unknown, (``rgbd``) does not apply to depth data, or is not installed."""
    if name not in BASELINES:
        raise BaselineError(f"unknown baseline {name!r} (known: {', '.join(BASELINES)})")
    b = BASELINES[name]
    if rgbd and b.rgbd_refusal:  # the data's verdict first: installing the package would not help
        raise BaselineError(b.rgbd_refusal)
    if not is_installed(name):
        raise BaselineError(f"baseline {name} needs the Python package {b.module}: pip install {b.pip}")


def parse_baselines(text: str | list[str] | tuple[str, ...], rgbd: bool = False) -> tuple[str, ...]:
    """``"kiss-icp,gicp"`` (or a list of names) -> the checked names, in order, each once."""
    names = [n.strip() for n in text.split(",")] if isinstance(text, str) else [str(n).strip() for n in text]
    names = [n for n in names if n]
    if not names:
        raise BaselineError(f"no baseline named (known: {', '.join(BASELINES)})")
    out: list[str] = []
    for n in names:
        check_baseline(n, rgbd)
        if n not in out:
            out.append(n)
    return tuple(out)


def run_baseline(name: str, dataset, progress: bool = True, max_frames: int | None = None,
                 max_range: float | None = None, use_point_times: bool = True) -> BaselineRun:
    """Run baseline ``name`` over ``dataset`` (or its first ``max_frames`` frames)."""
    rgbd = dataset.info.intrinsics is not None
    check_baseline(name, rgbd)
    if name == "kiss-icp":
        from flockmap.baselines.kiss import run_kiss_icp

        traj, busy = run_kiss_icp(dataset, progress=progress, max_frames=max_frames, max_range=max_range)
        return BaselineRun(name, traj, busy, {"max_range_m": max_range})
    if name == "gicp":
        from flockmap.baselines.gicp import run_gicp

        traj, busy = run_gicp(dataset, progress=progress, max_frames=max_frames, max_range=max_range,
                              use_point_times=use_point_times)
        return BaselineRun(name, traj, busy, {"max_range_m": max_range})
    from flockmap.baselines.kiss_slam import run_kiss_slam

    traj, busy, info = run_kiss_slam(dataset, progress=progress, max_frames=max_frames,
                                     use_point_times=use_point_times)
    return BaselineRun(name, traj, busy, info)
