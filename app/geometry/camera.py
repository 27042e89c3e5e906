"""The pinhole camera model shared by the RGB-D datasets, visual odometry, the TSDF and the simulator.

Conventions: the camera frame is OpenCV's (x right, y down, z forward). Pixel ``(u, v)`` has its
centre at integer coordinates, so ``u = fx * x / z + cx``. Depth images are float32 metres with
0 meaning "no measurement".
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flockmap.errors import FlockmapError


class CameraError(FlockmapError):
    """An intrinsics file is missing or malformed, or intrinsics do not fit an image."""


@dataclass(frozen=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if self.width <= 0 or self.height <= 0 or not all(math.isfinite(v) for v in values):
            raise CameraError(f"invalid camera intrinsics {self}")
        if self.fx <= 0 or self.fy <= 0:
            raise CameraError(f"camera focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def primesense(cls) -> CameraIntrinsics:
        """The PrimeSense/Kinect defaults used by ICL-NUIM and Open3D: 640x480, f=525, c=(319.5, 239.5)."""
        return cls(640, 480, 525.0, 525.0, 319.5, 239.5)

    @classmethod
    def from_json(cls, path: str | Path) -> CameraIntrinsics:
        """Read Open3D's ``camera_primesense.json`` layout (``intrinsic_matrix`` is column-major 3x3)."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
            K = np.asarray(data["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T
            width, height = int(data["width"]), int(data["height"])
        except FileNotFoundError:
            raise CameraError(f"{path}: no such intrinsics file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CameraError(f"{path}: not a readable JSON intrinsics file ({exc})") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise CameraError(
                f"{path}: intrinsics need 'width', 'height' and a 9-number 'intrinsic_matrix' ({exc})"
            ) from None
        try:
            return cls(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        except CameraError as exc:
            raise CameraError(f"{path}: {exc}") from None

    def to_json(self) -> dict:
        """The Open3D JSON layout (column-major ``intrinsic_matrix``)."""
        return {"width": self.width, "height": self.height,
                "intrinsic_matrix": [self.fx, 0.0, 0.0, 0.0, self.fy, 0.0, self.cx, self.cy, 1.0]}

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_open3d(self):
        import open3d as o3d

        return o3d.camera.PinholeCameraIntrinsic(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def scaled(self, factor: float) -> CameraIntrinsics:
        """Intrinsics of the image resized by ``factor`` (pixel centres stay consistent)."""
        return CameraIntrinsics(
            int(round(self.width * factor)), int(round(self.height * factor)),
            self.fx * factor, self.fy * factor,
            (self.cx + 0.5) * factor - 0.5, (self.cy + 0.5) * factor - 0.5,
        )

    def resized(self, width: int, height: int) -> CameraIntrinsics:
        """Intrinsics of the image resampled to ``width`` x ``height`` (each axis scaled on its own)."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(int(width), int(height), self.fx * sx, self.fy * sy,
                                (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def check_image(self, shape: tuple[int, ...], what: str) -> None:
        if tuple(shape[:2]) != (self.height, self.width):
            raise CameraError(
                f"{what}: image is {shape[1]}x{shape[0]} but the intrinsics are {self.width}x{self.height}"
            )

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Nx3 camera-frame points -> Nx2 pixel coordinates (points must have z > 0)."""
        p = np.asarray(points_camera, dtype=np.float64)
        return np.column_stack((self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy))

    def backproject(self, depth_m: np.ndarray, stride: int = 1, min_depth: float = 0.0,
                    max_depth: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """Depth image -> (Nx3 camera-frame points, Nx2 integer pixel (u, v)) of the valid pixels.

        ``stride`` takes every stride-th pixel in both directions. A pixel is valid when its depth is
        finite and in ``(min_depth, max_depth]``.
        """
        self.check_image(depth_m.shape, "depth")
        d = depth_m[::stride, ::stride]
        v, u = np.mgrid[0:self.height:stride, 0:self.width:stride]
        ok = np.isfinite(d) & (d > max(min_depth, 0.0)) & (d <= max_depth)
        z = d[ok].astype(np.float64)
        uu, vv = u[ok], v[ok]
        pts = np.column_stack(((uu - self.cx) * z / self.fx, (vv - self.cy) * z / self.fy, z))
        return pts, np.column_stack((uu, vv))
