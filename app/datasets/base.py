"""The dataset contract: a ``Frame`` per time step, streamed one at a time.

Every loader (see ``flockmap.datasets.registry``) returns an object satisfying :class:`Dataset`.
Frames are produced lazily by ``__iter__``: a long sequence never sits in memory whole.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Protocol

import numpy as np

from flockmap.fusion.imu import ImuNoise, ImuSamples
from flockmap.geometry.camera import CameraIntrinsics


@dataclass
class Frame:
    """One time step.

    ``points`` is Nx3 float64 in the sensor frame (metres); ``intensity`` is N float32 or None.
    ``imu`` holds the IMU samples with ``prev_timestamp < t <= timestamp`` (empty without an IMU).
    ``T_world_sensor_gt`` is the ground-truth pose when the dataset has one, else None.
    ``point_times`` is N float64 seconds of each point from ``timestamp`` (negative: before it) when
    the data records when each return was measured (a rolling sweep), else None; the LiDAR mapper
    deskews with them.

    RGB-D frames (formats ``icl``, ``tum``, ``flockmap-sim-rgbd``) also carry ``rgb`` (HxWx3 uint8,
    RGB order), ``depth`` (HxW float32 metres, 0 = invalid) and ``intrinsics``; the sensor is the
    camera (OpenCV frame: x right, y down, z forward), ``points`` is the depth back-projected with
    ``dataset.rgbd_cloud_stride``, ``intensity`` is None and ``source`` is the depth image.
    """

    index: int
    timestamp: float
    points: np.ndarray
    intensity: np.ndarray | None
    imu: ImuSamples
    T_world_sensor_gt: np.ndarray | None
    source: Path
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    intrinsics: CameraIntrinsics | None = None
    point_times: np.ndarray | None = None
    dynamic: np.ndarray | None = None  # (N,) bool: the point lies on a moving object (simulator labels; evaluation only)


@dataclass
class DatasetInfo:
    """What the pipeline needs to know about a sequence before its first frame."""

    name: str
    format: str
    root: Path
    timestamps: np.ndarray  # (K,) seconds, strictly increasing, one per frame
    gt_poses: np.ndarray | None  # (K, 4, 4) T_world_sensor, or None
    imu: ImuSamples | None = None  # the whole IMU stream (small: 200 Hz x 7 floats), or None
    T_imu_sensor: np.ndarray = field(default_factory=lambda: np.eye(4))
    imu_noise: ImuNoise | None = None  # densities from the dataset's metadata, if it has them
    imu_gaps: list[tuple[float, float]] = field(default_factory=list)  # (start_s, length_s)
    intrinsics: CameraIntrinsics | None = None  # RGB-D: the camera's (T_imu_sensor is T_imu_camera)
    frame_indexed: bool = False  # True when the ground truth is per frame index (Redwood .log), not timed

    @property
    def has_imu(self) -> bool:
        return self.imu is not None and len(self.imu) > 0


class Dataset(Protocol):
    info: DatasetInfo

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Frame]: ...


class DerivedDataset:
    """A dataset made from another's frames (a fault injected, movers deleted, frames already read):
    the :class:`Dataset` protocol over ``frames()``, a fresh iterator of ``n`` frames per call."""

    def __init__(self, info: DatasetInfo, frames: Callable[[], Iterator[Frame]], n: int):
        self.info, self._frames, self._n = info, frames, n

    @classmethod
    def from_frames(cls, info: DatasetInfo, frames: list[Frame]) -> "DerivedDataset":
        """Frames already read, with their dataset's info."""
        return cls(info, lambda: iter(frames), len(frames))

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[Frame]:
        return self._frames()
