"""From a registration's information matrix to the EKF's measurement covariance."""

from __future__ import annotations

import numpy as np

from flockmap.geometry import se3


def pose_measurement_covariance(
    information: np.ndarray,
    rmse: float,
    T_world_imu: np.ndarray,
    T_imu_sensor: np.ndarray,
    *,
    trans_floor: float,
    rot_floor_rad: float,
    rmse_scale: float,
) -> np.ndarray:
    """6x6 covariance over the filter's pose error ``[dp (world), dtheta (imu)]``.

    ``information`` is over a right perturbation ``[phi, rho]`` of ``T_world_sensor`` in the
    sensor frame (see ``flockmap.registration.information``). Its covariance ``rmse^2 * inv(information)``
    is carried to the IMU frame by the adjoint of ``T_imu_sensor``, then a floor is added: ICP
    errors are correlated and biased, so the raw estimate is far too confident on its own.
    """
    R_wi = T_world_imu[:3, :3]
    R_is, t_is = T_imu_sensor[:3, :3], T_imu_sensor[:3, 3]
    M = np.zeros((6, 6))
    M[0:3, 0:3] = R_wi @ se3.skew(t_is) @ R_is
    M[0:3, 3:6] = R_wi @ R_is
    M[3:6, 0:3] = R_is
    info = information + np.eye(6) * 1e-9 * max(np.trace(information), 1.0)
    cov_xi = rmse_scale * rmse**2 * np.linalg.inv(info)
    cov = M @ cov_xi @ M.T
    cov[0:3, 0:3] += np.eye(3) * trans_floor**2
    cov[3:6, 3:6] += np.eye(3) * rot_floor_rad**2
    return 0.5 * (cov + cov.T)
