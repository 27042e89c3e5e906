"""LiDAR scan-to-map odometry on small_gicp's incremental Gaussian voxel map (VGICP).

Three calls per frame, so a filter can sit between registration and mapping::

    scan = odom.prepare(points_sensor)                 # range crop, downsampling, covariances
    result = odom.register(scan, T_world_sensor_guess)  # VGICP against the local map
    odom.update_map(scan, T_world_sensor)               # with the pose the caller settled on

``register_frame`` chains them for callers without a filter.

The local map is small_gicp's ``GaussianVoxelMap``: one Gaussian (mean and covariance of every
point inserted into it) per ``map_voxel_size`` voxel, grown in place by each scan and forgetting
voxels that no scan has touched for ``map_horizon_scans`` scans (its LRU), so nothing is rebuilt
per call and the nearest-neighbour search is a native hash lookup. Registration is small_gicp's
voxelized GICP from the caller's guess (the EKF's prediction).

Large motion: when the adaptive threshold (kiss-icp's, :mod:`flockmap.registration.threshold`)
says the prediction has recently been off by more than a fine voxel, a first pass registers
onto a coarse voxel map (``coarse_voxel_size``, fed the same scans) with a gate that wide, and a
second fine pass starts from its result; the fine pass from the guess and the one through the
coarse map compete (more inliers, else the lower mean residual), so a coarse pass that settled
off cannot pull a good guess away. A coarse result that agrees with the fine pass from the
guess (it moves no point within ``max_range`` by half the fine gate, once the threshold rests on
measured corrections) needs no second fine pass. At 10 Hz with an IMU the coarse pass never
runs; at 2 Hz (nuScenes, metres between frames) it does every frame.

Information: small_gicp's final Hessian ``H = sum J^T M J`` is over a right perturbation
``[rotation, translation]`` of ``T_world_sensor`` (``T * exp(delta)``, small_gicp's own update),
the convention of :mod:`flockmap.registration.information`; ``M`` whitens each residual by the
GICP covariances. ``inlier_rmse`` is the whitened residual's RMS per dimension,
``sqrt(2 * error / (3 * inliers))`` (unitless), so that ``inlier_rmse^2 * inv(information)`` is
the least-squares covariance estimate, the same estimator as ``rmse^2 * inv(J^T J)`` of the
point-to-plane form. A registration is refused when its information leaves a motion nearly
unconstrained (:func:`flockmap.registration.information.conditioning` below
``min_conditioning``: a corridor, an open field) or too few points matched (``min_fitness``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property

import numpy as np

# small_gicp's OpenMP threads spin 300,000 times (libgomp's default) before they sleep; on a machine
# whose cores are busy with other work, those spins fight over the cores (measured: 5.5 instead of
# 15 frames/s at two threads). A short spin keeps the hand-off fast on a quiet machine. Set before
# small_gicp loads its bundled libgomp; a value the user set wins.
os.environ.setdefault("GOMP_SPINCOUNT", "10000")
import small_gicp  # noqa: E402

from flockmap.geometry import se3
from flockmap.registration.deskew import Sweep
from flockmap.registration.information import conditioning
from flockmap.registration.result import RegistrationResult
from flockmap.registration.threshold import AdaptiveThreshold
from flockmap.registration.voxel import crop_range, voxel_centroids
from flockmap.ranges import Count, Fraction, NonNegative, NonNegativeInt, Positive


@dataclass(frozen=True)
class OdometryParams:
    """LiDAR scan-to-map VGICP odometry (small_gicp); lengths in metres."""

    min_range: NonNegative = 1.0  # m, drop returns closer than this (the vehicle itself)
    max_range: Positive = 80.0  # m
    voxel_size: Positive = 0.5  # m, downsampling of the scan that is registered and mapped
    max_points: NonNegativeInt = 3000  # the first scan denser than this settles a coarser downsampling voxel (up to map_voxel_size) that keeps at most this many points; 0: voxel_size always
    map_voxel_size: Positive = 1.0  # m, one Gaussian per voxel in the local map (VGICP correspondences)
    coarse_voxel_size: Positive = 4.0  # m, voxels of the coarse map of the first pass when the prediction is uncertain
    map_horizon_scans: Count = 100  # a voxel no scan has added to in this many scans leaves the local map
    covariance_neighbours: Count = 10  # neighbours of each scan point's covariance (GICP)
    icp_max_iterations: Count = 30
    threshold_initial: Positive = 2.0  # m, correspondence distance before motion statistics exist
    threshold_min: Positive = 0.3  # m
    threshold_max: Positive = 5.0  # m
    threshold_sigma_scale: Positive = 3.0  # threshold = scale * sigma of recent prediction errors
    min_fitness: Fraction = 0.3  # below this fraction of matched points a registration is a failure
    min_conditioning: Fraction = 0.003  # below this (unit-free) conditioning a registration is degenerate
    num_threads: NonNegativeInt = 0  # registration and covariance threads; 0: OMP_NUM_THREADS, else the CPUs the process may use


@dataclass(frozen=True)
class PreparedScan:
    """A scan ready for registration. Its covariances are computed on first use, so a caller may
    drop points first (``dataclasses.replace(scan, source_points=...)``: the new scan computes them
    from the points it keeps, never from the dropped ones)."""

    points: np.ndarray  # Kx3 sensor frame, range-cropped, full resolution
    source_points: np.ndarray  # Nx3 sensor frame, at voxel_size: what is registered and mapped
    covariance_neighbours: int = 10
    num_threads: int = 1
    sweep: Sweep | None = None  # of ``points``: a deskewed motion-distorted sweep's times and origins

    @property
    def empty(self) -> bool:
        return len(self.source_points) == 0

    @cached_property
    def cloud(self) -> small_gicp.PointCloud | None:
        """The source points with their GICP covariances (None: too few points for covariances)."""
        if len(self.source_points) <= self.covariance_neighbours:  # small_gicp would print warnings
            return None
        cloud = small_gicp.PointCloud(np.ascontiguousarray(self.source_points, dtype=np.float64))
        small_gicp.estimate_covariances(cloud, small_gicp.KdTree(cloud, num_threads=self.num_threads),
                                        num_neighbors=self.covariance_neighbours, num_threads=self.num_threads)
        return cloud


class LidarOdometry:
    def __init__(self, params: OdometryParams):
        self.params = params
        self.threads = params.num_threads or available_threads()
        self.map = _voxel_map(params.map_voxel_size, params.map_horizon_scans)
        self._coarse = _voxel_map(params.coarse_voxel_size, params.map_horizon_scans)
        self.threshold = AdaptiveThreshold(
            params.threshold_initial, params.threshold_min, params.threshold_max,
            params.threshold_sigma_scale, params.max_range,
        )
        self._T_last: np.ndarray | None = None
        # the scans' downsampling voxel: settled by the first scan with more than max_points returns
        self.voxel_size = params.voxel_size
        self._voxel_settled = not params.max_points
        self.coarse_passes = 0  # registrations that ran the coarse pass (the prediction was uncertain)
        self.coarse_chosen = 0  # ... and whose result came through it
        self.coarse_agreed = 0  # ... and whose coarse result agreed with the fine pass from the guess (no second fine pass)

    def prepare(self, points_sensor: np.ndarray, sweep: Sweep | None = None) -> PreparedScan:
        """Range crop and downsampling; the covariances follow on first use (:class:`PreparedScan`).
        ``sweep``: the points' times and origins when they were deskewed (cropped with them)."""
        p = self.params
        cropped, kept = crop_range(np.asarray(points_sensor, dtype=np.float64), p.min_range, p.max_range,
                                   return_index=True)
        if not self._voxel_settled and len(cropped) > p.max_points:
            self.voxel_size = scan_voxel_size(cropped, p.voxel_size, p.map_voxel_size, p.max_points)
            self._voxel_settled = True
        source = voxel_centroids(cropped, self.voxel_size) if len(cropped) else np.zeros((0, 3))
        return PreparedScan(cropped, source, p.covariance_neighbours, self.threads,
                            None if sweep is None else sweep.subset(kept))

    def register(self, scan: PreparedScan, T_world_sensor_guess: np.ndarray) -> RegistrationResult:
        """VGICP of the scan onto the local map, from the guess (coarse first when it is uncertain)."""
        p = self.params
        if self.map.size() == 0:
            return _failure(T_world_sensor_guess, "the local map is empty")
        if scan.empty:
            return _failure(T_world_sensor_guess, "no points left after range cropping")
        if scan.cloud is None:
            return _failure(T_world_sensor_guess, f"only {len(scan.source_points)} points after downsampling")
        thr = self.threshold.value
        T_guess = np.asarray(T_world_sensor_guess, dtype=np.float64)
        res = self._align(self.map, scan.cloud, T_guess, p.map_voxel_size)
        if thr > p.map_voxel_size:
            # the coarse pass is a second candidate, not a replacement: on a shallow 4 m voxel map it
            # can settle a few degrees off, and a fine pass from there then finds a wrong minimum
            # (measured: 2.4 degrees, 74% inliers) while the fine pass from the guess was right
            coarse = self._align(self._coarse, scan.cloud, T_guess, max(thr, p.coarse_voxel_size))
            if coarse.num_inliers >= p.min_fitness * len(scan.source_points):
                self.coarse_passes += 1
                # a coarse result that moves no point within max_range by half the fine gate from
                # the fine pass's pose starts the second fine pass in its basin, and it lands there
                # (measured: KITTI, 0.05-0.17 m apart, landed within 1.7 mm; nuScenes up to 0.96 m,
                # within 6 cm): the fine pass from the guess stands, one fine pass fewer. Not
                # before the threshold has measured corrections: the first scans build the map the
                # rest align to, and the simulated worlds' first 2 s (standing still, 21 such
                # registrations) then picked the second pass's mm more often than chance: the
                # ATE at 30% moving returns rose by 0.2-7% on all five seeds without this
                apart = self.threshold.model_error(se3.relative(np.asarray(res.T_target_source),
                                                                np.asarray(coarse.T_target_source)))
                if not self.threshold.measured or apart > 0.5 * p.map_voxel_size:
                    via_coarse = self._align(self.map, scan.cloud, coarse.T_target_source, p.map_voxel_size)
                    if _better(via_coarse, res):
                        res = via_coarse
                        self.coarse_chosen += 1
                else:
                    self.coarse_agreed += 1
        fitness = res.num_inliers / len(scan.source_points)
        if fitness < p.min_fitness:
            return _failure(T_world_sensor_guess, f"fitness {fitness:.2f} below {p.min_fitness:.2f}", fitness=fitness)
        T = np.array(res.T_target_source)
        info = 0.5 * (res.H + res.H.T)
        cond = conditioning(info, scan.source_points)
        if cond < p.min_conditioning:
            return _failure(T_world_sensor_guess, f"degenerate: conditioning {cond:.1e} below {p.min_conditioning:.1e} "
                            "(some motion is unconstrained)", fitness=fitness)
        rmse = float(np.sqrt(2.0 * res.error / (3.0 * max(res.num_inliers, 1))))
        motion = 0.0 if self._T_last is None else float(np.linalg.norm(se3.relative(self._T_last, T)[:3, 3]))
        self.threshold.update(se3.relative(T_world_sensor_guess, T), motion)
        return RegistrationResult(T, fitness, rmse, info, int(res.iterations), True)

    def _align(self, voxel_map, cloud, T_init: np.ndarray, max_distance: float):
        return small_gicp.align(voxel_map, cloud, T_init, max_correspondence_distance=max_distance,
                                num_threads=self.threads, max_iterations=self.params.icp_max_iterations)

    def update_map(self, scan: PreparedScan, T_world_sensor: np.ndarray, insert: bool = True) -> None:
        """The scan's pose ``T_world_sensor`` settled (the motion statistics' last pose); with
        ``insert``, the scan joins the local (and coarse) voxel maps there (a caller that filters
        scans before they join inserts them later with :meth:`insert`)."""
        self._T_last = np.array(T_world_sensor, dtype=np.float64)
        if insert:
            self.insert(scan, self._T_last)

    def insert(self, scan: PreparedScan, T_world_sensor: np.ndarray) -> None:
        """Insert the scan into the local (and coarse) voxel maps at ``T_world_sensor``."""
        if scan.cloud is None:
            return
        self.map.insert(scan.cloud, T_world_sensor)
        self._coarse.insert(scan.cloud, T_world_sensor)

    def register_frame(self, points_sensor: np.ndarray, T_world_sensor_guess: np.ndarray) -> RegistrationResult:
        """prepare + register + update_map with the registered pose (or the guess on failure)."""
        scan = self.prepare(points_sensor)
        result = self.register(scan, T_world_sensor_guess)
        self.update_map(scan, result.T_target_source if result.converged else T_world_sensor_guess)
        return result


def scan_voxel_size(points: np.ndarray, voxel_size: float, largest: float, max_points: int) -> float:
    """The downsampling voxel, from ``voxel_size`` up to ``largest``, that keeps at most
    ``max_points`` of ``points`` (``largest`` when none does): registration, covariances and the
    local map's insertion cost in proportion to the points, and past a few thousand well-spread
    ones the accuracy grows slowly, so a dense sensor registers about as many as a sparse one.
    Measured (2-core VM, interleaved pairs against kiss-icp): a KITTI scan keeps 10.0k points at
    0.5 m and 3.9k at 1.0 m, and at 1.0 m flockmap ran 1.30x kiss-icp's frames/s instead of
    0.79x, its RPE 0.1078 instead of 0.1103 m. The budget, 3000 (kiss-icp registers about 2.3k
    points of a KITTI scan), leaves the simulated 50 m worlds (2.1-2.6k points on their first
    scans at 0.5 m) and the motion-distorted 100 m world (2.9k) as they are; the 100 and 150 m
    worlds with more register slightly coarser: the motion-distorted 150 m world (3.8k) at 0.62 m,
    1.63x instead of 1.46x, its ATE 0.0102 instead of 0.0090 m (docs/RESULTS.md). Bisection to
    2% of the voxel (the count falls with the voxel, though not strictly: the grid moves with
    the cloud's corner)."""
    def count(v: float) -> int:
        return len(voxel_centroids(points, v))

    if count(voxel_size) <= max_points:
        return float(voxel_size)
    lo, hi = float(voxel_size), float(largest)  # count(lo) > max_points
    if count(hi) > max_points:
        return hi
    while hi - lo > 0.02 * lo:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if count(mid) > max_points else (lo, mid)
    return hi


def available_threads() -> int:
    """The threads ``num_threads = 0`` means: ``OMP_NUM_THREADS`` when set, else the CPUs this
    process may run on (its affinity, not the machine's count: a sweep worker pinned to one CPU
    runs one thread, so its sums are the same bit for bit on every executor)."""
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def _voxel_map(leaf: float, horizon: int) -> small_gicp.GaussianVoxelMap:
    m = small_gicp.GaussianVoxelMap(leaf)
    m.set_lru(horizon=horizon, clear_cycle=max(1, min(10, horizon // 10)))
    return m


def _better(a, b) -> bool:
    """Whether alignment ``a`` beats ``b`` (two fine alignments of the same scan onto the same map):
    clearly more inliers (2% of them), else at about the same count the lower mean residual."""
    if a.num_inliers > 1.02 * b.num_inliers:
        return True
    if a.num_inliers < 0.98 * b.num_inliers:
        return False
    return a.error / max(a.num_inliers, 1) < b.error / max(b.num_inliers, 1)


def _failure(T_guess: np.ndarray, reason: str, fitness: float = 0.0) -> RegistrationResult:
    return RegistrationResult(np.array(T_guess, dtype=np.float64), fitness, float("inf"), np.zeros((6, 6)), 0, False,
                              reason=reason)
