"""The IMU model: ideal readings from the analytic trajectory plus MEMS noise.

The IMU frame is the body frame (x forward, y left, z up). At each sample time:

* gyro  = body angular velocity + gyro bias + white noise                      [rad/s]
* accel = R_world_imu^T (a_world - g_world) + accel bias + white noise          [m/s^2]
  (specific force; ``g_world = (0, 0, -9.80665)``, so a resting IMU reads +9.81 on z).

Noise follows the continuous-time (Kalibr / EuRoC ``sensor.yaml``) convention of
``SimImuConfig``:

* ``accel_noise_density`` [m/s^2/sqrt(Hz)], ``gyro_noise_density`` [rad/s/sqrt(Hz)]:
  white noise of one sample has sigma ``density * sqrt(rate_hz)``;
* ``accel_bias_random_walk`` [m/s^3/sqrt(Hz)], ``gyro_bias_random_walk`` [rad/s^2/sqrt(Hz)]:
  the bias takes a Gaussian step of sigma ``random_walk * sqrt(dt)`` every sample;
* ``accel_bias_initial_sigma`` [m/s^2], ``gyro_bias_initial_sigma`` [rad/s]: the biases at t=0.

Each noise channel has its own random stream, so a shorter run's samples are a prefix of a
longer run's with the same seed.
"""

from __future__ import annotations

import numpy as np

from flockmap.config import SimImuConfig
from flockmap.simulator.trajectory import Trajectory
from flockmap.fusion.imu import GRAVITY_M_S2, ImuNoise, ImuSamples

G_WORLD = np.array([0.0, 0.0, -GRAVITY_M_S2])


def imu_meta_entries(c: SimImuConfig, samples: int, until: str) -> list[tuple]:
    """The ``imu`` section of a simulator's ``meta.yaml``; ``until`` says where the stream ends."""
    return [
        ("rate_hz", c.rate_hz, f"sample k at t = k / rate_hz, {until}"),
        ("accel_noise_density", c.accel_noise_density, "m/s^2/sqrt(Hz)"),
        ("gyro_noise_density", c.gyro_noise_density, "rad/s/sqrt(Hz)"),
        ("accel_bias_random_walk", c.accel_bias_random_walk, "m/s^3/sqrt(Hz)"),
        ("gyro_bias_random_walk", c.gyro_bias_random_walk, "rad/s^2/sqrt(Hz)"),
        ("accel_bias_initial_sigma", c.accel_bias_initial_sigma, "m/s^2"),
        ("gyro_bias_initial_sigma", c.gyro_bias_initial_sigma, "rad/s"),
        ("samples", samples),
    ]


def sample_times(rate_hz: float, t_last: float) -> np.ndarray:
    """IMU sample times k / rate_hz from 0 to ``t_last`` inclusive."""
    n = int(np.floor(t_last * rate_hz + 1e-6)) + 1
    return np.arange(n) / rate_hz


class ImuModel:
    name = "imu"

    def __init__(self, cfg: SimImuConfig) -> None:
        self.cfg = cfg

    @property
    def noise(self) -> ImuNoise:
        """The densities in the form the fusion code consumes."""
        c = self.cfg
        return ImuNoise(c.accel_noise_density, c.gyro_noise_density, c.accel_bias_random_walk,
                        c.gyro_bias_random_walk)

    @staticmethod
    def ideal(trajectory: Trajectory, t: np.ndarray) -> ImuSamples:
        """Noise- and bias-free readings at times ``t`` (analytic derivatives of the tour)."""
        st = trajectory.state(t)
        R = st.R_world_body
        accel = np.einsum("nji,nj->ni", R, st.acceleration - G_WORLD)  # R^T (a - g)
        return ImuSamples(t=st.t, gyro=st.angular_velocity_body, accel=accel)

    def measure(self, trajectory: Trajectory, t: np.ndarray, seed: int | None,
                noise: bool = True) -> ImuSamples:
        """Readings at times ``t``; with ``noise=False`` (or ``seed=None``) they are ideal."""
        clean = self.ideal(trajectory, t)
        if not noise or seed is None:
            return clean
        c, n = self.cfg, len(clean)
        dt = 1.0 / c.rate_hz
        streams = [np.random.default_rng([seed, 202, k]) for k in range(4)]

        def walk(stream, initial_sigma, random_walk):
            b0 = stream.normal(0.0, initial_sigma, size=(1, 3))
            steps = stream.normal(0.0, random_walk * np.sqrt(dt), size=(max(n - 1, 0), 3))
            return np.cumsum(np.concatenate([b0, steps]), axis=0)[:n]

        accel_bias = walk(streams[0], c.accel_bias_initial_sigma, c.accel_bias_random_walk)
        gyro_bias = walk(streams[1], c.gyro_bias_initial_sigma, c.gyro_bias_random_walk)
        accel_white = streams[2].normal(0.0, c.accel_noise_density * np.sqrt(c.rate_hz), size=(n, 3))
        gyro_white = streams[3].normal(0.0, c.gyro_noise_density * np.sqrt(c.rate_hz), size=(n, 3))
        return ImuSamples(t=clean.t, gyro=clean.gyro + gyro_bias + gyro_white,
                          accel=clean.accel + accel_bias + accel_white)
