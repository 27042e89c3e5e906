"""flockmap: LiDAR- and RGB-D-inertial mapping on Open3D (EKF fusion, PSO registration, loop closure).

The library in ten lines::

    import flockmap

    mapper = flockmap.LidarMapper()                  # or LidarMapper(flockmap.load_config("my.yaml"))
    for points, t in my_driver():                    # (N, 3) metres in the sensor frame, seconds
        T_world_sensor = mapper.register_frame(points, t)
    trajectory = mapper.finish()                     # optimised after loop closure
    mapper.save("results/run")                       # what ``flockmap run`` writes

The names below are imported on first use, so ``import flockmap`` stays light (no Open3D yet).
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("flockmap")
except PackageNotFoundError:  # a source tree that is not installed
    __version__ = "unknown"

_EXPORTS = {
    "LidarMapper": "flockmap.mappers.lidar",
    "RgbdMapper": "flockmap.mappers.rgbd",
    "FlockmapConfig": "flockmap.config",
    "load_config": "flockmap.config",
    "CameraIntrinsics": "flockmap.geometry.camera",
    "Trajectory": "flockmap.io.trajectory",
    "read_trajectory": "flockmap.io.trajectory",
    "evaluate": "flockmap.evaluation.metrics",
    "FlockmapError": "flockmap.errors",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'flockmap' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
