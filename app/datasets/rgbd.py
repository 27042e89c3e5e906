"""RGB-D frames: image reading, intrinsics discovery and the lazy frame stream of the RGB-D loaders.

Shared by ``icl`` (:mod:`flockmap.datasets.icl`), ``tum`` (:mod:`flockmap.datasets.tum`) and
``flockmap-sim-rgbd`` (:mod:`flockmap.datasets.sim_rgbd`). Conventions:

* colour images (PNG or JPEG) are read as HxWx3 uint8 in RGB order;
* depth images must be single-channel 16-bit PNGs: ``depth_m = value / depth_scale``, 0 means no
  measurement, and depth beyond ``dataset.depth_max`` is set to 0 as well;
* the camera frame is OpenCV's (x right, y down, z forward) and the intrinsics are a
  :class:`flockmap.geometry.camera.CameraIntrinsics`: from one JSON at the dataset root in Open3D's
  layout (``camera*.json`` or ``intrinsic*.json``), else the PrimeSense defaults
  (640x480, fx = fy = 525, cx = 319.5, cy = 239.5);
* ``Frame.points`` is the depth back-projected into the camera frame, every
  ``dataset.rgbd_cloud_stride``-th pixel in both directions (what a point-cloud odometry such as
  kiss-icp is given, as kiss-icp's own TUM loader does); ``Frame.intensity`` is None.

Images are read one frame at a time in ``__iter__`` (:class:`RgbdSequence`); opening a dataset
only checks that every listed file exists.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from flockmap.config import DatasetConfig
from flockmap.datasets.base import DatasetInfo
from flockmap.datasets.generic import ScanSequence
from flockmap.errors import DatasetError
from flockmap.geometry.camera import CameraError, CameraIntrinsics

log = logging.getLogger(__name__)

COLOR_EXTENSIONS = (".png", ".jpg", ".jpeg")
INTRINSICS_GLOBS = ("camera*.json", "intrinsic*.json")


def _decode(path: Path, flags: int, what: str) -> np.ndarray:
    import cv2  # loaded on first use: the CLI imports every loader

    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such file") from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read ({exc.strerror or exc})") from None
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise DatasetError(f"{path}: cannot decode the {what} (empty, corrupt or not an image)")
    return image


def read_color(path: Path) -> np.ndarray:
    """A colour image as HxWx3 uint8, RGB order."""
    import cv2

    return cv2.cvtColor(_decode(path, cv2.IMREAD_COLOR, "colour image"), cv2.COLOR_BGR2RGB)


def read_depth(path: Path, depth_scale: float, depth_max: float = np.inf) -> np.ndarray:
    """A 16-bit depth PNG as HxW float32 metres; 0 (and anything beyond ``depth_max``) = invalid."""
    import cv2

    raw = _decode(path, cv2.IMREAD_UNCHANGED, "depth image")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        channels = 1 if raw.ndim == 2 else raw.shape[2]
        raise DatasetError(
            f"{path}: depth must be a single-channel 16-bit PNG, got {channels}-channel {raw.dtype}"
        )
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    depth[depth > depth_max] = 0.0
    return depth


def load_intrinsics(path: Path) -> CameraIntrinsics:
    """Open3D-layout intrinsics JSON, errors as one-line DatasetErrors naming the file."""
    try:
        return CameraIntrinsics.from_json(path)
    except CameraError as exc:
        raise DatasetError(str(exc)) from None


def find_intrinsics(root: Path) -> tuple[CameraIntrinsics, str]:
    """The intrinsics of a dataset root and where they came from (for messages)."""
    found = sorted({p for pattern in INTRINSICS_GLOBS for p in root.glob(pattern) if p.is_file()})
    if len(found) > 1:
        raise DatasetError(f"{root}: several intrinsics files ({', '.join(p.name for p in found)}); keep one")
    if found:
        return load_intrinsics(found[0]), str(found[0])
    log.info("%s: no camera*.json or intrinsic*.json; using the PrimeSense default intrinsics", root)
    return CameraIntrinsics.primesense(), f"PrimeSense defaults; no camera*.json or intrinsic*.json in {root}"


def _size(shape: tuple[int, ...]) -> str:
    return f"{shape[1]}x{shape[0]}"


class RgbdSequence(ScanSequence):
    """Colour/depth image pairs streamed as RGB-D :class:`~flockmap.datasets.base.Frame` objects.

    ``info.intrinsics`` must be set; ``intrinsics_from`` says where they came from (a file, or the
    defaults) for the size-mismatch message. ``listed[k]`` optionally says where frame k's colour
    and depth files are listed (e.g. ``rgb.txt line 7``), for the missing-file message.
    """

    def __init__(self, info: DatasetInfo, color: list[Path], depth: list[Path], indices: list[int],
                 cfg: DatasetConfig, depth_scale: float, intrinsics_from: str,
                 listed: list[tuple[str, str]] | None = None):
        if info.intrinsics is None or len(color) != len(depth):
            raise AssertionError("an RGB-D sequence needs intrinsics and one depth image per colour image")
        self.color = list(color)
        self.depth_scale = float(depth_scale)
        self.depth_max = cfg.depth_max
        self.stride = cfg.rgbd_cloud_stride
        self.intrinsics_from = intrinsics_from
        self.listed = listed
        super().__init__(info, depth, indices, cfg.skip_bad_frames)

    def check_files(self) -> None:
        for k, pair in enumerate(zip(self.color, self.scans)):
            for which, path in enumerate(pair):
                if not path.is_file():
                    where = f" (listed in {self.listed[k][which]})" if self.listed else ""
                    problem = "no such file" if not path.exists() else "not a regular file"
                    raise DatasetError(f"{path}: {problem}{where}")

    def read_sensor(self, k: int) -> dict:
        color_path, depth_path = self.color[k], self.scans[k]
        rgb = read_color(color_path)
        depth = read_depth(depth_path, self.depth_scale, self.depth_max)
        if rgb.shape[:2] != depth.shape:
            raise DatasetError(
                f"{depth_path}: depth image is {_size(depth.shape)} but its colour image {color_path} "
                f"is {_size(rgb.shape)}"
            )
        intr = self.info.intrinsics
        if depth.shape != (intr.height, intr.width):
            raise DatasetError(
                f"{depth_path}: image is {_size(depth.shape)} but the intrinsics ({self.intrinsics_from}) "
                f"are {intr.width}x{intr.height}"
            )
        points, _ = intr.backproject(depth, stride=self.stride)
        return {"points": points, "intensity": None, "rgb": rgb, "depth": depth, "intrinsics": intr}
