"""A scenario's movers and their output files (``simulator.dynamic > 0``).

::

    dynamic/labels/NNNNNN.npy   int16 per point of scans/NNNNNN.bin: the mover it lies on, -1 static
    dynamic/tracks.csv          every mover's ground-truth pose at every scan time
                                (``timestamp,id,kind,x,y,z,yaw,length,width,height``)

``meta.yaml`` gains ``dynamic_fraction`` (the movers' share of the returns of the written scans),
``dynamic_target`` (the requested ``simulator.dynamic``) and the mover counts. Nothing of this
exists for a static world, whose files stay byte for byte what they were.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np

from flockmap.io.atomic import atomic_write_bytes, atomic_write_text
from flockmap.simulator.movers import CALIBRATION_SCANS, calibrate, draw_pool, pose_cache
from flockmap.simulator.outdir import SimulationError, remove_stale_frames

DYNAMIC_DIR = "dynamic"
LABELS = "dynamic/labels"
TRACKS = "dynamic/tracks.csv"
_LABEL_RE = re.compile(r"^\d{6}\.npy$")


def label_path(root: Path, index: int) -> Path:
    return Path(root) / LABELS / f"{index:06d}.npy"


def read_labels(path: Path) -> np.ndarray:
    """(N,) int16 mover index per point (-1: static)."""
    return np.load(path, allow_pickle=False)


def add_movers(sc) -> None:
    """Draw the seeded pool for ``sc`` (a :class:`~flockmap.simulator.Scenario`) and keep as many
    movers as make about ``sc.cfg.dynamic`` of the returns hit them (over the whole tour)."""
    cfg = sc.cfg
    times = sc.scan_times()
    sensor_xy = sc.T_world_lidar(times)[:, :2, 3]
    pool = draw_pool(sc.world, cfg.seed, sensor_xy, times)
    sample = np.unique(np.linspace(0, len(times) - 1, CALIBRATION_SCANS).round().astype(int))
    poses = sc.T_world_lidar(times[sample])
    cache = pose_cache(pool, times[sample])

    # the static world's hits of the calibration scans are cast once; each trial casts only its movers
    max_range = sc.lidar.cfg.max_range
    rays = []
    for T in poses:
        dirs = sc.lidar.directions @ T[:3, :3].T
        origins = np.broadcast_to(T[:3, 3], dirs.shape)
        rays.append((origins, dirs, sc.world.raycast(origins, dirs)))

    def measure(movers) -> float:
        """The movers' share of the noise-free returns (those within max_range) of the sample scans."""
        on, total = 0, 0
        for k, (origins, dirs, static) in zip(sample, rays):
            hits, mover = movers.occlude(static, origins, dirs, float(times[k]), max_range)
            kept = hits.t <= max_range
            on += int(np.count_nonzero(mover[kept] >= 0))
            total += int(np.count_nonzero(kept))
        return on / max(total, 1)

    try:
        sc.movers, sc.calibrated_fraction = calibrate(pool, len(sc.world.objects), cfg.dynamic, measure, cache)
    except ValueError as exc:
        raise SimulationError(f"simulator.dynamic = {cfg.dynamic:g} is out of reach on the {cfg.size} m world "
                              f"({exc}); ask for less") from None


class DynamicWriter:
    """Writes the per-scan labels while the scans are written, the tracks at the end."""

    def __init__(self, out_dir: Path, sc) -> None:
        self.out_dir, self.sc = Path(out_dir), sc
        (self.out_dir / LABELS).mkdir(parents=True, exist_ok=True)

    def write_labels(self, index: int, mover_id: np.ndarray) -> int:
        """Write scan ``index``'s labels; returns how many of its points lie on movers."""
        buf = io.BytesIO()
        np.save(buf, mover_id.astype("<i2"), allow_pickle=False)
        atomic_write_bytes(label_path(self.out_dir, index), buf.getvalue())
        return int(np.count_nonzero(mover_id >= 0))

    def finish(self, frames: int, times: np.ndarray) -> None:
        remove_stale_frames(self.out_dir / LABELS, frames, _LABEL_RE)
        atomic_write_text(self.out_dir / TRACKS, self.sc.movers.tracks_csv(times))


def dynamic_meta(sc, fraction: float | None) -> list[tuple]:
    kinds = [m.kind for m in sc.movers.movers]
    return [
        ("dynamic_target", sc.cfg.dynamic, "simulator.dynamic: the fraction of returns asked to hit movers"),
        ("dynamic_fraction", round(float(fraction or 0.0), 6), "returns of the written scans that hit movers"),
        ("movers", [("cars", kinds.count("car")), ("pedestrians", kinds.count("pedestrian"))]),
    ]


def dynamic_files() -> list[tuple]:
    return [
        ("dynamic_labels", LABELS + "/", "NNNNNN.npy, int16 per point: mover index, -1 static"),
        ("dynamic_tracks", TRACKS, "timestamp,id,kind,x,y,z,yaw,length,width,height per scan and mover"),
    ]
