"""The RGB-D simulator's output folder (the ``flockmap-sim-rgbd`` format, version 1), written atomically.

The TUM RGB-D layout, plus the IMU, the scene and the metadata::

    rgb/000000.png ...    colour, 8-bit RGB PNG
    depth/000000.png ...  depth, 16-bit PNG, ``depth_scale`` (5000) units per metre, 0 = invalid
    rgb.txt, depth.txt    TUM lists: 'timestamp filename' ('%.9f', frame k at k / rate_hz)
    groundtruth.txt       TUM 'timestamp tx ty tz qx qy qz qw' of T_world_camera per frame
    imu.csv               EuRoC layout (as the LiDAR simulator's, flockmap.simulator.writer)
    camera.json           the intrinsics in Open3D's layout (so the folder also reads as --format tum)
    world.ply             the room mesh (binary PLY, per-object vertex colours)
    meta.yaml             format, version, seed, rates, camera and noise settings, T_imu_camera, files

PNGs are encoded by OpenCV at a fixed compression level: the same images give the same bytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flockmap.io.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text
from flockmap.geometry.camera import CameraIntrinsics

FORMAT = "flockmap-sim-rgbd"
VERSION = 1
FILES = {
    "rgb": "rgb",
    "depth": "depth",
    "rgb_list": "rgb.txt",
    "depth_list": "depth.txt",
    "groundtruth": "groundtruth.txt",
    "imu": "imu.csv",
    "camera": "camera.json",
    "world": "world.ply",
    "meta": "meta.yaml",
}
IMAGE_NAME = "{:06d}.png"
PNG_COMPRESSION = 1  # zlib level: noisy images compress only ~5% better at 9, at three times the time


def image_name(kind: str, index: int) -> str:
    """``rgb/000012.png`` / ``depth/000012.png``: the name as listed in rgb.txt / depth.txt."""
    return f"{FILES[kind]}/{IMAGE_NAME.format(index)}"


def write_png(path: Path, image: np.ndarray) -> Path:
    """An HxWx3 uint8 RGB or HxW uint16 image as PNG."""
    import cv2

    pixels = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, data = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the image")
    return atomic_write_bytes(path, data.tobytes())


def write_image_list(path: Path, times: np.ndarray, kind: str, what: str) -> Path:
    """A TUM image list (three '#' header lines, then 'timestamp filename')."""
    lines = [f"# {what} images", "# file: flockmap simulate --sensor rgbd", "# timestamp filename"]
    lines += [f"{t:.9f} {image_name(kind, k)}" for k, t in enumerate(times)]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def write_camera_json(path: Path, intrinsics: CameraIntrinsics) -> Path:
    return atomic_write_json(path, intrinsics.to_json())
