"""The ``flockmap-sim-rgbd`` format, written by ``flockmap simulate --sensor rgbd``.

The TUM layout (:mod:`flockmap.datasets.tum`: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` of
T_world_camera, ``rgb/`` and ``depth/`` PNGs) plus::

    meta.yaml   format: flockmap-sim-rgbd; camera: {width, height, fx, fy, cx, cy, depth_scale, ...};
                T_imu_camera: 4x4 nested list; imu: {accel_noise_density, gyro_noise_density,
                accel_bias_random_walk, gyro_bias_random_walk, rate_hz}
    imu.csv     EuRoC layout, ns (as the LiDAR simulator's)

The intrinsics and the depth scale come from ``meta.yaml`` (a ``dataset.depth_scale`` set in the
config overrides the latter); the sensor is the camera: ``DatasetInfo.T_imu_sensor`` is
``T_imu_camera``.
"""

from __future__ import annotations

from pathlib import Path

from flockmap.config import DatasetConfig
from flockmap.datasets.base import DatasetInfo
from flockmap.datasets.generic import require_folder
from flockmap.datasets.rgbd import RgbdSequence
from flockmap.datasets.sim import meta_number, load_sim_imu, meta_imu, meta_transform, read_sim_meta
from flockmap.datasets.tum import read_tum_layout
from flockmap.errors import DatasetError
from flockmap.geometry.camera import CameraError, CameraIntrinsics

FORMAT = "flockmap-sim-rgbd"


def meta_camera(meta: dict, meta_path: Path) -> tuple[CameraIntrinsics, float]:
    """The ``camera`` section: (intrinsics, depth scale in PNG units per metre)."""
    cam = meta.get("camera")
    if not isinstance(cam, dict):
        raise DatasetError(f"{meta_path}: missing section camera")
    v = {k: meta_number(cam, k, meta_path, "camera.") for k in ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")}
    if v["depth_scale"] <= 0 or v["width"] != int(v["width"]) or v["height"] != int(v["height"]):
        raise DatasetError(f"{meta_path}: camera.width and camera.height must be integers and camera.depth_scale > 0")
    try:
        intr = CameraIntrinsics(int(v["width"]), int(v["height"]), v["fx"], v["fy"], v["cx"], v["cy"])
    except CameraError as exc:
        raise DatasetError(f"{meta_path}: {exc}") from None
    return intr, v["depth_scale"]


class SimRgbdDataset(RgbdSequence):
    def __init__(self, root: str | Path, cfg: DatasetConfig):
        root = require_folder(root)
        meta_path, meta = read_sim_meta(root, FORMAT)
        intrinsics, depth_scale = meta_camera(meta, meta_path)
        T_imu_camera = meta_transform(meta, "T_imu_camera", meta_path)
        noise, rate_hz = meta_imu(meta, meta_path)
        layout = read_tum_layout(root)
        imu, gaps = load_sim_imu(root / "imu.csv", cfg, layout.t, rate_hz)
        info = DatasetInfo(
            name=root.name, format=FORMAT, root=root, timestamps=layout.t, gt_poses=layout.gt_poses,
            imu=imu, T_imu_sensor=T_imu_camera, imu_noise=noise, imu_gaps=gaps, intrinsics=intrinsics,
        )
        super().__init__(info, layout.color, layout.depth, list(range(len(layout.t))), cfg,
                         cfg.depth_scale or depth_scale, f"camera in {meta_path}", layout.listed)
