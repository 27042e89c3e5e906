"""The simulator's output folder (the ``flockmap-sim`` format, version 1), written atomically.

::

    scans/000000.bin ...  float32 little-endian x, y, z, intensity per point, LiDAR frame
    point_times/000000.bin ...  only with motion distortion: float32 little-endian seconds of each
                          point of the same scan from its stamp (the sweep's end, so <= 0)
    times.txt             one scan timestamp per line, seconds, '%.9f' (scan k at k / rate_hz)
    imu.csv               EuRoC layout: '#timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_z [m s^-2]'
    groundtruth.txt       TUM 'timestamp tx ty tz qx qy qz qw' of T_world_lidar per scan
    world.ply             the world mesh (binary PLY, vertex colours)
    meta.yaml             format, version, seed, sizes, rates, sensor settings, extrinsics, files

Every file goes through a temporary file and a rename (``flockmap.io.atomic``); every number is
formatted deterministically, so the same inputs give the same bytes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import yaml

from flockmap.io.atomic import atomic_path, atomic_write_bytes, atomic_write_text
from flockmap.fusion.imu import ImuSamples
from flockmap.geometry import se3

FORMAT = "flockmap-sim"
VERSION = 1
FILES = {
    "scans": "scans",
    "times": "times.txt",
    "imu": "imu.csv",
    "groundtruth": "groundtruth.txt",
    "world": "world.ply",
    "meta": "meta.yaml",
    "point_times": "point_times",
}
IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
GT_HEADER = "# timestamp tx ty tz qx qy qz qw"
SCAN_NAME = "{:06d}.bin"


def scan_path(out_dir: Path, index: int) -> Path:
    return Path(out_dir) / FILES["scans"] / SCAN_NAME.format(index)


def write_scan(path: Path, points: np.ndarray, intensity: np.ndarray) -> Path:
    data = np.empty((len(points), 4), dtype="<f4")
    data[:, :3] = points
    data[:, 3] = intensity
    return atomic_write_bytes(path, data.tobytes())


def point_times_path(out_dir: Path, index: int) -> Path:
    return Path(out_dir) / FILES["point_times"] / SCAN_NAME.format(index)


def prepare_point_times(out_dir: Path, enabled: bool) -> Path | None:
    """The ``point_times`` folder when ``enabled`` (created); else a previous run's is removed."""
    folder = Path(out_dir) / FILES["point_times"]
    if enabled:
        folder.mkdir(exist_ok=True)
        return folder
    if folder.is_dir():
        for p in folder.iterdir():
            if p.is_file():
                p.unlink()
        folder.rmdir()
    return None


def write_point_times(path: Path, seconds: np.ndarray) -> Path:
    return atomic_write_bytes(path, np.asarray(seconds, dtype="<f4").tobytes())


def read_point_times(path: Path) -> np.ndarray:
    """(N,) float64 seconds from the scan's stamp."""
    return np.fromfile(path, dtype="<f4").astype(np.float64)


def read_scan(path: Path) -> np.ndarray:
    """(N, 4) float32: x, y, z, intensity."""
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def write_times(path: Path, times: np.ndarray) -> Path:
    return atomic_write_text(path, "".join(f"{t:.9f}\n" for t in times))


def write_imu_csv(path: Path, imu: ImuSamples) -> Path:
    ns = np.rint(np.asarray(imu.t) * 1e9).astype(np.int64)
    vals = np.column_stack([imu.gyro, imu.accel])
    lines = [IMU_HEADER] + [
        f"{n}," + ",".join(f"{v:.9f}" for v in row) for n, row in zip(ns.tolist(), vals.tolist())
    ]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def write_groundtruth(path: Path, times: np.ndarray, T_world_lidar: np.ndarray) -> Path:
    lines = [GT_HEADER]
    for t, T in zip(times, T_world_lidar):
        q = se3.to_quat_xyzw(T[:3, :3])
        q = -q if q[3] < 0 else q  # one sign per rotation: w >= 0
        vals = [t, *T[:3, 3], *q]
        lines.append(" ".join(f"{v:.9f}" for v in vals))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def write_world_ply(path: Path, mesh: o3d.geometry.TriangleMesh) -> Path:
    with atomic_path(path, suffix=".ply") as tmp:
        ok = o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False,
                                        write_vertex_normals=False, write_vertex_colors=True,
                                        write_triangle_uvs=False)
        if not ok:
            raise OSError(f"{path}: Open3D could not write the world mesh")
    return Path(path)


def _scalar(value: Any) -> str:
    return yaml.safe_dump([value], default_flow_style=True, width=1_000_000).strip()[1:-1]


def render_yaml(entries: list[tuple], indent: int = 0) -> list[str]:
    """YAML lines from ``(key, value[, comment])`` tuples; a list of tuples as value nests."""
    lines = []
    pad = "  " * indent
    for entry in entries:
        key, value = entry[0], entry[1]
        comment = f"  # {entry[2]}" if len(entry) > 2 and entry[2] else ""
        if isinstance(value, list) and value and isinstance(value[0], tuple):
            lines.append(f"{pad}{key}:{comment}")
            lines += render_yaml(value, indent + 1)
        else:
            lines.append(f"{pad}{key}: {_scalar(value)}{comment}")
    return lines


def write_meta(path: Path, entries: list[tuple], layout: str = "app/simulator/writer.py") -> Path:
    """``meta.yaml`` from :func:`render_yaml` entries; the header names the module documenting the layout."""
    header = f"# flockmap simulator output; see {layout} for the folder layout\n"
    return atomic_write_text(path, header + "\n".join(render_yaml(entries)) + "\n")
