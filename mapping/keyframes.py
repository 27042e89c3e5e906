"""Keyframe selection by travelled distance and rotation since the last keyframe."""

from __future__ import annotations

import numpy as np

from registration import se3


class KeyframeSelector:
    def __init__(self, distance_m: float, angle_deg: float):
        self.distance_m = distance_m
        self.angle_rad = np.radians(angle_deg)
        self._T_last: np.ndarray | None = None

    def is_keyframe(self, T_world_sensor: np.ndarray) -> bool:
        """True for the first pose and for every pose far enough from the last keyframe."""
        if self._T_last is not None:
            T_rel = se3.relative(self._T_last, T_world_sensor)
            if np.linalg.norm(T_rel[:3, 3]) < self.distance_m and se3.rotation_angle(T_rel[:3, :3]) < self.angle_rad:
                return False
        self._T_last = T_world_sensor.copy()
        return True
