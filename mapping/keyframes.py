"""Keyframe selection by travelled distance, rotation and overlap with the last keyframe.

A pose becomes a keyframe when it has moved ``distance_m`` or turned ``angle_deg`` since the last
keyframe, or when (given the scan) less than ``min_overlap`` of its occupied voxels
(``overlap_voxel`` metres, in the world) are shared with the last keyframe's: turning a corner
or entering a new space changes the view faster than the distance says.
"""

from __future__ import annotations

import numpy as np

from flockmap.geometry import se3
from flockmap.registration.int_hash import KeySet
from flockmap.registration.voxel import voxel_keys


class KeyframeSelector:
    def __init__(self, distance_m: float, angle_deg: float, min_overlap: float | None = None,
                 overlap_voxel: float = 1.0):
        self.distance_m = distance_m
        self.angle_rad = np.radians(angle_deg)
        self.min_overlap = min_overlap
        self.overlap_voxel = overlap_voxel
        self._T_last: np.ndarray | None = None
        self._keys_last: KeySet | None = None  # the last keyframe's occupied voxels
        self.last_overlap: float | None = None  # of the last pose tested against a scan

    def _keys(self, T_world_sensor: np.ndarray, points_sensor: np.ndarray) -> np.ndarray:
        """The world voxel key of every point (repeats included)."""
        return voxel_keys(points_sensor, self.overlap_voxel, T_world_sensor)

    def overlap(self, T_world_sensor: np.ndarray, points_sensor: np.ndarray) -> float:
        """Fraction of the scan's occupied voxels that the last keyframe's scan also occupies."""
        if self._keys_last is None or len(points_sensor) == 0:
            return 1.0
        occupied, shared = self._keys_last.shared(self._keys(T_world_sensor, points_sensor))
        return shared / occupied

    def is_keyframe(self, T_world_sensor: np.ndarray, points_sensor: np.ndarray | None = None) -> bool:
        """True for the first pose and every pose far enough from the last keyframe (it then becomes the last)."""
        use_overlap = self.min_overlap is not None and points_sensor is not None
        if self._T_last is not None:
            T_rel = se3.relative(self._T_last, T_world_sensor)
            near = (np.linalg.norm(T_rel[:3, 3]) < self.distance_m
                    and se3.rotation_angle(T_rel[:3, :3]) < self.angle_rad)
            if near and use_overlap:
                self.last_overlap = self.overlap(T_world_sensor, points_sensor)
                near = self.last_overlap >= self.min_overlap
            if near:
                return False
        self._T_last = T_world_sensor.copy()
        if use_overlap:
            self._keys_last = KeySet(self._keys(T_world_sensor, points_sensor))
        return True
