"""Adaptive correspondence threshold, after kiss-icp (Vizzo et al., RA-L 2023).

The threshold is a multiple of the standard deviation of the motion-prediction error: how far
the registration had to move points away from where the prediction put them.
"""

from __future__ import annotations

import numpy as np

from flockmap.geometry import se3


class AdaptiveThreshold:
    def __init__(self, initial: float, minimum: float, maximum: float, sigma_scale: float,
                 max_range: float, min_motion: float = 0.05):
        self.initial, self.minimum, self.maximum = initial, minimum, maximum
        self.sigma_scale = sigma_scale
        self.max_range = max_range
        self.min_motion = min_motion
        self._sum_sq = 0.0
        self._count = 0

    def model_error(self, T_correction: np.ndarray) -> float:
        """Upper bound on how far the correction moves a point within ``max_range``."""
        theta = se3.rotation_angle(T_correction[:3, :3])
        return 2.0 * self.max_range * np.sin(theta / 2.0) + float(np.linalg.norm(T_correction[:3, 3]))

    def update(self, T_correction: np.ndarray, motion: float) -> None:
        """Record one registration's correction; frames that hardly moved say nothing."""
        if motion >= self.min_motion:
            self._sum_sq += self.model_error(T_correction) ** 2
            self._count += 1

    @property
    def measured(self) -> bool:
        """Whether the threshold rests on recorded corrections (else it is ``initial``)."""
        return self._count > 0

    @property
    def value(self) -> float:
        if self._count == 0:
            return self.initial
        sigma = np.sqrt(self._sum_sq / self._count)
        return float(np.clip(self.sigma_scale * sigma, self.minimum, self.maximum))
