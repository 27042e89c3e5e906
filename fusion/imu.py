"""IMU samples and the IMU noise model (continuous-time densities)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from flockmap.ranges import NonNegative

GRAVITY_M_S2 = 9.80665
#: beyond these no IMU measures (1000 g; 1000 rad/s is 57,000 deg/s): a corrupt sample, not motion
MAX_ACCEL_M_S2 = 1.0e4
MAX_GYRO_RAD_S = 1.0e3


def implausible(gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """Rows whose angular rate or specific force no IMU could measure."""
    return (np.abs(gyro) > MAX_GYRO_RAD_S).any(axis=-1) | (np.abs(accel) > MAX_ACCEL_M_S2).any(axis=-1)


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time noise densities, as in Kalibr / EuRoC ``sensor.yaml``.

    White noise of a sample at rate ``f`` has standard deviation ``density * sqrt(f)``; a bias
    random walk grows by ``random_walk * sqrt(dt)`` per step. Defaults are those of a consumer
    MEMS IMU (Bosch BMI088 class datasheet values, rounded up).
    """

    accel_noise_density: NonNegative = 2.0e-3  # m/s^2/sqrt(Hz)
    gyro_noise_density: NonNegative = 2.4e-4  # rad/s/sqrt(Hz)
    accel_bias_random_walk: NonNegative = 3.0e-4  # m/s^3/sqrt(Hz)
    gyro_bias_random_walk: NonNegative = 2.0e-5  # rad/s^2/sqrt(Hz)


@dataclass(frozen=True)
class ImuSamples:
    """A batch of IMU samples, times in seconds, measured in the IMU frame.

    ``gyro`` is angular velocity (rad/s), ``accel`` specific force (m/s^2, gravity included,
    i.e. about +9.81 on the up axis when at rest).
    """

    t: np.ndarray  # (N,)
    gyro: np.ndarray  # (N, 3)
    accel: np.ndarray  # (N, 3)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @staticmethod
    def empty() -> "ImuSamples":
        return ImuSamples(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))

    def between(self, t0: float, t1: float) -> "ImuSamples":
        """Samples with ``t0 < t <= t1`` (the samples belonging to the frame at ``t1``)."""
        lo, hi = np.searchsorted(self.t, [t0, t1], side="right")
        return ImuSamples(self.t[lo:hi], self.gyro[lo:hi], self.accel[lo:hi])
