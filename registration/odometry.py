"""LiDAR scan-to-map odometry on Open3D point-to-plane ICP.

Three calls per frame, so a filter can sit between registration and mapping::

    scan = odom.prepare(points_sensor)                 # range crop + voxel downsampling
    result = odom.register(scan, T_world_sensor_guess)  # ICP against the local map
    odom.update_map(scan, T_world_sensor)               # with the pose the caller settled on

``register_frame`` chains them for callers without a filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from flockmap.geometry import se3
from flockmap.registration.information import point_to_plane_information
from flockmap.registration.local_map import LocalMap
from flockmap.registration.normals import knn_normals
from flockmap.registration.result import RegistrationResult
from flockmap.registration.threshold import AdaptiveThreshold
from flockmap.registration.voxel import crop_range, downsample, to_o3d
from flockmap.ranges import Count, Fraction, NonNegative, Positive

reg = o3d.pipelines.registration


@dataclass(frozen=True)
class OdometryParams:
    """LiDAR scan-to-map ICP odometry; lengths in metres."""

    min_range: NonNegative = 1.0  # m, drop returns closer than this (the vehicle itself)
    max_range: Positive = 80.0  # m
    voxel_size: Positive = 1.0  # m, downsampling of the scan that is registered
    map_voxel_size: Positive = 0.8  # m, one point per voxel in the local map
    local_map_radius: Positive = 80.0  # m, map points kept around the sensor
    normal_radius: Positive = 1.6  # m, normals of map points come from the scan they were added with
    normal_max_nn: Count = 20
    icp_max_iterations: Count = 30
    icp_relative_rmse: Positive = 1.0e-4
    threshold_initial: Positive = 2.0  # m, correspondence distance before motion statistics exist
    threshold_min: Positive = 0.3  # m
    threshold_max: Positive = 5.0  # m
    threshold_sigma_scale: Positive = 3.0  # threshold = scale * sigma of recent prediction errors
    min_fitness: Fraction = 0.3  # below this fraction of matched points a registration is a failure


@dataclass(frozen=True)
class PreparedScan:
    points: np.ndarray  # Kx3 sensor frame, range-cropped, full resolution
    source_points: np.ndarray  # Nx3 sensor frame, ICP resolution
    map_points: np.ndarray  # Mx3 sensor frame, map resolution

    @property
    def empty(self) -> bool:
        return len(self.source_points) == 0


class LidarOdometry:
    def __init__(self, params: OdometryParams):
        self.params = params
        self.map = LocalMap(params.map_voxel_size, params.local_map_radius)
        self.threshold = AdaptiveThreshold(
            params.threshold_initial, params.threshold_min, params.threshold_max,
            params.threshold_sigma_scale, params.max_range,
        )
        self._criteria = reg.ICPConvergenceCriteria(
            relative_fitness=1e-6, relative_rmse=params.icp_relative_rmse, max_iteration=params.icp_max_iterations
        )
        self._T_last: np.ndarray | None = None

    def prepare(self, points_sensor: np.ndarray) -> PreparedScan:
        p = self.params
        cropped = crop_range(points_sensor, p.min_range, p.max_range)
        map_points = downsample(cropped, p.map_voxel_size)
        return PreparedScan(cropped, downsample(map_points, p.voxel_size), map_points)

    def register(self, scan: PreparedScan, T_world_sensor_guess: np.ndarray) -> RegistrationResult:
        """Point-to-plane ICP of the scan onto the local map, from the guess."""
        p = self.params
        if len(self.map) == 0:
            return _failure(T_world_sensor_guess, "the local map is empty")
        if scan.empty:
            return _failure(T_world_sensor_guess, "no points left after range cropping")
        thr = self.threshold.value
        estimation = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=thr))
        source = to_o3d(scan.source_points)
        res = reg.registration_icp(source, self.map.cloud, thr, T_world_sensor_guess, estimation, self._criteria)
        T = np.asarray(res.transformation).copy()
        corr = np.asarray(res.correspondence_set)
        if len(corr) < 6 or res.fitness < p.min_fitness:
            return _failure(T_world_sensor_guess, f"fitness {res.fitness:.2f} below {p.min_fitness:.2f}",
                            fitness=res.fitness)
        info, rmse = point_to_plane_information(
            scan.source_points[corr[:, 0]], self.map.points[corr[:, 1]], self.map.normals[corr[:, 1]], T
        )
        motion = 0.0 if self._T_last is None else float(np.linalg.norm(se3.relative(self._T_last, T)[:3, 3]))
        self.threshold.update(se3.relative(T_world_sensor_guess, T), motion)
        return RegistrationResult(T, float(res.fitness), rmse, info, -1, True)

    def update_map(self, scan: PreparedScan, T_world_sensor: np.ndarray) -> None:
        """Insert the scan's points that fall in new voxels, with normals from the scan itself."""
        p = self.params
        self._T_last = T_world_sensor.copy()
        pts_world = se3.transform_points(T_world_sensor, scan.map_points)
        new, keys = self.map.new_points(pts_world)
        if len(new):
            normals_sensor, ok = knn_normals(scan.map_points[new], scan.map_points, p.normal_max_nn,
                                             p.normal_radius, viewpoint=np.zeros(3))
            # a point without a plane around it waits for a later scan that sees more of it
            new, keys = new[ok], keys[ok]
            self.map.add(pts_world[new], normals_sensor[ok] @ T_world_sensor[:3, :3].T, keys)
        self.map.remove_far(T_world_sensor[:3, 3])

    def register_frame(self, points_sensor: np.ndarray, T_world_sensor_guess: np.ndarray) -> RegistrationResult:
        """prepare + register + update_map with the registered pose (or the guess on failure)."""
        scan = self.prepare(points_sensor)
        result = self.register(scan, T_world_sensor_guess)
        self.update_map(scan, result.T_target_source if result.converged else T_world_sensor_guess)
        return result


def _failure(T_guess: np.ndarray, reason: str, fitness: float = 0.0) -> RegistrationResult:
    return RegistrationResult(T_guess.copy(), fitness, float("inf"), np.zeros((6, 6)), 0, False, reason=reason)
