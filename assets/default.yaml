# flockmap defaults, generated from the code by `make defaults` (flockmap.config.defaults_yaml):
# edit the declarations, not this file. A user config holds only what it changes; it is merged
# over these key by key and validated (unknown keys, NaN and broken rules are errors).
dataset:  # Reading datasets (formats, tolerance of bad frames and IMU gaps, RGB-D depth).
  format: auto  # auto | flockmap-sim | flockmap-sim-rgbd | kitti | generic | icl | tum | rosbag
  skip_bad_frames: false  # true: skip unreadable/empty/non-finite scans with a warning each
  allow_imu_gaps: false  # true: run through IMU gaps, predicting with constant velocity
  imu_gap_factor: 10.0  # (> 1) a gap is an IMU interval longer than this many nominal periods
  scan_clock_window: 100  # (>= 0) LiDAR scans in the clock fit that removes stamp jitter (below 3: stamps as given)
  kitti_sequence: null  # pick a sequence when a KITTI root holds several
  default_rate_hz: 10.0  # (> 0) generic folders with no timestamps at all
  depth_scale: null  # (> 0) RGB-D depth PNG units per metre; null: the format's (icl 1000, tum 5000, flockmap-sim-rgbd meta.yaml)
  depth_max: 4.0  # (> 0) m, RGB-D depth beyond this is invalid (0 in Frame.depth, not in Frame.points)
  rgbd_rate_hz: 30.0  # (> 0) icl: frame k at t = k / rgbd_rate_hz (the layout has no timestamps)
  rgbd_cloud_stride: 4  # (>= 1) RGB-D Frame.points: every stride-th depth pixel in both directions, back-projected
  lidar_topic: null  # rosbag: the sensor_msgs/PointCloud2 topic; null: the bag's only one
  imu_topic: null  # rosbag: the sensor_msgs/Imu topic; null: the bag's only one (or no IMU)
  extrinsics: null  # a 4x4 T_imu_sensor text file that overrides the dataset's own (every format)
  start_frame: 0  # (>= 0) skip this many frames at the start of the sequence (they are never read)
  imu_accel_scale: 1.0  # (> 0) rosbag: multiplies the Imu accelerations (9.80665 for IMUs that report g, e.g. Livox)
preprocess:  # The range crop of every LiDAR scan (``OdometryParams.min_range``/``max_range``).
  min_range: 1.0  # (>= 0) m, drop returns closer than this (the vehicle itself)
  max_range: 80.0  # (> 0) m
  deskew: imu  # scans with per-point times: imu (constant velocity without an IMU) | constant-velocity | none
odometry:  # LiDAR scan-to-map VGICP odometry (registration/odometry.py ``OdometryParams``, less the range crop).
  voxel_size: 0.5  # (> 0) m, downsampling of the scan that is registered and mapped
  max_points: 3000  # (>= 0) the first scan denser than this settles a coarser downsampling voxel (up to map_voxel_size) that keeps at most this many points; 0: voxel_size always
  map_voxel_size: 1.0  # (> 0) m, one Gaussian per voxel in the local map (VGICP correspondences)
  coarse_voxel_size: 4.0  # (> 0) m, voxels of the coarse map of the first pass when the prediction is uncertain
  map_horizon_scans: 100  # (>= 1) a voxel no scan has added to in this many scans leaves the local map
  covariance_neighbours: 10  # (>= 1) neighbours of each scan point's covariance (GICP)
  icp_max_iterations: 30  # (>= 1)
  threshold_initial: 2.0  # (> 0) m, correspondence distance before motion statistics exist
  threshold_min: 0.3  # (> 0) m
  threshold_max: 5.0  # (> 0) m
  threshold_sigma_scale: 3.0  # (> 0) threshold = scale * sigma of recent prediction errors
  min_fitness: 0.3  # (>= 0, <= 1) below this fraction of matched points a registration is a failure
  min_conditioning: 0.003  # (>= 0, <= 1) below this (unit-free) conditioning a registration is degenerate
  num_threads: 0  # (>= 0) registration and covariance threads; 0: OMP_NUM_THREADS, else the CPUs the process may use
ekf:  # The EKF (fusion/ekf.py ``EkfParams``), its IMU noise and the odometry updates' R.
  q_scale: 5.0  # (> 0) multiplies the IMU noise densities in the filter (unmodelled effects)
  cv_accel_sigma: 3.0  # (> 0) m/s^2/sqrt(Hz), process noise of the constant-velocity model
  cv_gyro_sigma: 0.5  # (> 0) rad/s/sqrt(Hz)
  nis_gate_probability: 0.999  # (> 0, < 1) chi-square gate on the 6-dof innovation
  max_consecutive_rejections: 3  # (>= 0) outliers "reject": then the filter re-anchors on the odometry pose
  outliers: downweight  # an update past the NIS gate: downweight (Huber: R * sqrt(NIS / gate)) | reject (then re-anchor after max_consecutive_rejections)
  use_imu: true  # false: constant-velocity model even when the data has an IMU
  accel_noise_density: null  # (> 0) null: from the dataset's metadata, else ImuNoise's MEMS defaults
  gyro_noise_density: null  # (> 0)
  accel_bias_random_walk: null  # (> 0)
  gyro_bias_random_walk: null  # (> 0)
  r_trans_floor: 0.002  # (> 0) m, smallest standard deviation of an odometry position update (the scan-to-map error, a few mm)
  r_rot_floor_deg: 0.02  # (> 0) deg, smallest standard deviation of an odometry rotation update
  r_rmse_scale: 1.0  # (>= 0) R = floor^2 + scale * rmse^2 * inv(information)
  adaptive_r: false  # innovation-based (windowed covariance matching) scaling of R
  adaptive_window: 30  # (>= 1) updates in the matching window
ground:  # The ground as a height, roll and pitch measurement of a ground vehicle (registration/ground.py ``GroundParams``).
  enabled: false  # a ground vehicle: fuse the scan's ground against the mapped ground (height, roll, pitch)
  cell_size: 1.0  # (> 0) m, cells of the ground height map
  min_range: 3.0  # (>= 0) m, horizontal distance from the sensor of the ground returns used ...
  max_range: 30.0  # (> 0) m ... and the farthest
  below_sensor_m: 0.5  # (>= 0) m, ground candidates lie at least this far below the sensor
  plane_threshold: 0.1  # (> 0) m, a return this close to the scan's fitted ground plane is ground
  max_tilt_deg: 10.0  # (> 0, <= 180) the fitted plane's normal is at most this far from the world's up
  residual_gate: 0.3  # (> 0) m, ground returns this far from their cell's mapped height are left out
  insert_range: 20.0  # (> 0) m, ground returns this close fill the ground height map ...
  max_observations: 3  # (>= 1) ... a cell averages its first this many scans, then stays as it is
  map_radius: 100.0  # (> 0) m, cells farther from the sensor are dropped
  min_points: 200  # (>= 1) fewer matched ground returns: no measurement
  height_floor: 0.01  # (> 0) m, smallest standard deviation of a ground height measurement
  tilt_floor_deg: 0.05  # (> 0) deg, smallest standard deviation of its roll and pitch
  sigma_scale: 1.0  # (>= 0) covariance = floor^2 + scale * rmse^2 * inv(J^T J)
map:  # The exported voxel map (LiDAR).
  voxel_size: 0.2  # (> 0) m, exported voxel point map (first point per voxel kept)
  keyframe_distance: 1.0  # (> 0) m, without a back end a scan joins the map after this much travel ...
  keyframe_angle_deg: 10.0  # (> 0, <= 180) ... or this much rotation since the last scan that joined it
  background: true  # keyframes, loop closure and the map's views on a second thread, in order: the same results in less wall time; false: inline
  visibility:  # Removal of moving objects' trails (mapping/visibility.py ``VisibilityParams``): map points a keyframe sees through.
    enabled: true  # remove map points that a keyframe's scan sees through (moving objects' trails)
    odometry_filter: true  # register and map only the scan points in space that no scan lags_s earlier saw free (after an IMU prediction only)
    lags_s: [0.2, 0.5, 1.0, 2.0]  # (> 0) s, the ages of the earlier scans odometry_filter asks
    odometry_map_delay_s: 0.5  # (>= 0) s, the odometry's local map takes each scan this late, without what the scans lags_s before and up to this after it saw through; 0: at once
    odometry_map_delay_min_scans: 2  # (>= 1) ... only when at least this many scans come within the delay (the first five intervals' median period); a 2 Hz sensor's scans go in at once
    scan_window_s: 5.0  # (>= 0) s, a keyframe's points join the map only once every scan this close to it in time (before and after) has judged them, without those one saw through; 0: at once, judged by the keyframes' views only
    movers_gate: true  # the per-scan tests above (and the keyframes' views) run only while a probe sees movers (mapping/moving_points.py MoverGate); false: always
    movers_probe_s: 0.5  # (> 0) s, how often the probe tests the scan's registered points, against the scan this much older
    movers_threshold: 0.005  # (> 0, <= 1) the fraction of them that scan must have seen through to open the gate ...
    movers_hold_s: 10.0  # (> 0) s, ... which stays open this long after the probe (what waited while it was open is judged either way)
    movers_lone_hold_s: 2.0  # (> 0) s, ... but only this long after a probe that followed a quiet one (a static world's rare spike; at most movers_hold_s)
    azimuth_res_deg: 0.5  # (> 0) deg, range image columns
    elevation_res_deg: 1.0  # (> 0) deg, range image rows
    window: 3  # (>= 1) pixels, the minimum filter's width (odd): the nearest return of the neighbourhood
    margin_m: 0.1  # (>= 0) m, a point must lie this far in front of the measured range ...
    margin_frac: 0.0025  # (>= 0) ... plus this fraction of its range
    min_range: 1.0  # (>= 0) m, nearer map points are not judged (the vehicle)
    max_range: 40.0  # (> 0) m, farther map points are not judged (a pixel spans too much there)
    ground_test: true  # also remove low points standing on ground that a keyframe saw bare (ERASOR-style bins)
    bin_range_m: 1.0  # (> 0) m, radial size of the ground test's polar bins (sensor frame, horizontal)
    bin_azimuth_deg: 2.0  # (> 0) deg, angular size of the bins
    bin_min_points: 3  # (>= 1) returns a bin needs before it says anything
    flat_height_m: 0.15  # (> 0) m, a bin whose returns span at most this height saw bare ground
    ground_margin_m: 0.1  # (>= 0) m, map points this far above such a bin's highest return are removed ...
    low_height_m: 0.6  # (> 0) m, ... up to this height above its lowest (higher ones: the range test's job)
backend:  # The LiDAR back end (mapping/backend.py ``BackendParams``): keyframes, loop closure, gtsam graph.
  keyframe_distance: 2.0  # (> 0) m
  keyframe_angle_deg: 15.0  # (> 0, <= 180)
  keyframe_min_overlap: 0.5  # (>= 0, <= 1) a keyframe also when less of the scan's voxels are shared with the last
  keyframe_overlap_voxel: 1.0  # (> 0) m, voxels of that overlap test
  keyframe_voxel: 0.2  # (> 0) m, stored keyframe scans (verification and map rebuild)
  odom_sigma_trans_per_m: 0.01  # (>= 0) odometry edge: sigma grows with sqrt(distance)...
  odom_sigma_rot_deg_per_m: 0.05  # (>= 0)
  odom_sigma_trans_floor: 0.01  # (> 0) ... from these floors (m, deg)
  odom_sigma_rot_floor_deg: 0.05  # (> 0)
  loop_min_separation: 20  # (>= 1) keyframes between a candidate and the current one
  loop_radius: 8.0  # (>= 0) m
  loop_radius_per_m: 0.02  # (>= 0) m of extra radius per m travelled since the candidate
  loop_max_rot_deg: 5.0  # (>= 0) a loop may correct the estimate's rotation by this much ...
  loop_rot_per_m_deg: 0.02  # (>= 0) ... plus this per metre travelled since the candidate
  loop_sc_max_distance: 0.15  # (>= 0, <= 1) Scan Context distance of a candidate ...
  loop_sc_ratio: 0.8  # (> 0, <= 1) ... at most this fraction of the next-best other place's (distinctive)
  loop_verify_distance: 0.3  # (> 0) m, correspondence distance of the geometric check ...
  loop_min_fitness: 0.5  # (> 0, <= 1) ... the fraction of keyframe points within it ...
  loop_max_rmse: 0.2  # (> 0) m ... and their RMS distance
  loop_submap_half: 3  # (>= 0) keyframes each side of the candidate in its submap
  loop_info_scale: 0.01  # (> 0) multiplies the loop edges' information
  loop_kernel: cauchy  # cauchy | huber | null
  loop_kernel_scale: 3.0  # (> 0) in sigmas: a true loop's whitened residual is ~sqrt(6) = 2.4
  loop_cooldown: 3  # (>= 0) keyframes without new loop search after an accepted loop
  loop_retry_after: 5  # (>= 0) keyframes before a rejected candidate's neighbourhood is tried again
  rmse_floor: 0.03  # (> 0) m, the smallest residual sigma a loop's information is scaled by
  loop_pso: true  # false: loop candidates are verified by ICP alone (no PSO->ICP)
  map_rebuild_distance: 0.2  # (> 0) m, rebuild the map when optimisation moved a keyframe this far (one map voxel)
  revisit_radius: 2.0  # (>= 0) m, a keyframe this near an older one holding its scan keeps only what adds to the map (0: every keyframe keeps its scan)
  enabled: true  # keyframes, loop closure (ICP / PSO->ICP verified), gtsam pose graph
rgbd:  # The RGB-D path: ORB visual odometry, EKF with the IMU, ORB loops, TSDF.
  vo:  # ORB visual odometry (registration/vo_params.py ``VoParams`` documents every key).
    nfeatures: 1000  # (>= 1) keypoints per image
    fast_threshold: 20  # (>= 0, <= 255) FAST corner threshold (grey levels); lower finds more, weaker corners
    orb_scale_factor: 1.2  # (> 1) pyramid decimation ratio
    orb_levels: 8  # (>= 1) pyramid levels
    grid: [1, 1]  # (>= 1) (rows, cols) bucketing of keypoints; (1, 1) = none
    ratio: 0.8  # (> 0, <= 1) Lowe's ratio test on the two nearest Hamming distances
    max_hamming: 80  # (>= 0) a match farther than this (of 256 bits) is rejected
    guided_radius_px: 0.0  # (>= 0) > 0: only match within this radius of the predicted position
    min_depth: 0.1  # (>= 0) m; nearer (and 0) is invalid
    max_depth: 4.0  # (> 0) m; farther is ignored
    depth_edge: 0.03  # (> 0) a keypoint whose 5x5 depth spread exceeds this fraction of its depth lies on an edge and gets no 3-D point
    pnp_reprojection_px: 2.0  # (> 0) RANSAC inlier threshold
    pnp_iterations: 200  # (>= 1)
    pnp_confidence: 0.999  # (> 0, < 1)
    min_inliers: 25  # (>= 1) fewer PnP inliers: the feature path failed, try the fallback
    dense_stride: 8  # (>= 1) current-frame depth pixels used by the refinement: every n-th in x and y
    map_stride: 2  # (>= 1) the keyframe's vertex/normal maps are at this stride
    dense_iterations: 6  # (>= 0)
    dense_max_distance: 0.05  # (> 0) m, point-to-point gate of the projective association
    pixel_sigma_floor: 0.5  # (> 0) px, the reprojection noise never assumed below this
    depth_sigma_floor: 0.001  # (> 0) m, the point-to-plane noise never assumed below this
    information_scale: 100.0  # (> 0) every information is divided by this (see the module docstring)
    kf_min_inliers: 120  # (>= 0) fewer PnP inliers against the keyframe: this frame becomes one
    kf_min_overlap: 0.7  # (>= 0, <= 1) fraction of depth points associated with the keyframe
    kf_max_translation: 0.3  # (> 0) m from the keyframe
    kf_max_rotation_deg: 20.0  # (> 0, <= 180)
    fallback_scale: 0.5  # (> 0, <= 1) images are resized by this for it (0.5: 320x240)
    fallback_iterations: [10, 5]  # (>= 1) per pyramid level, coarse to fine
    fallback_depth_diff: 0.03  # (> 0) Open3D's depth_diff_max (m)
    fallback_min_overlap: 0.6  # (>= 0, <= 1) a fallback pose explaining less of the depth fails ...
    fallback_max_rmse: 0.02  # (> 0) ... and so does one with a larger point-to-plane RMS (m)
    fallback_icp_iterations: 15  # (>= 0) the point-to-plane polish after Open3D ...
    fallback_first_gate: 0.2  # (> 0) ... starts with this association gate (m), halving to dense_max_distance
    fallback_prior_m: 0.01  # (> 0) the polish after Open3D is held to its answer by a prior this wide ...
    fallback_prior_deg: 0.5  # (> 0) ... in translation and rotation (directions the depth does not fix)
    reloc_stride: 8  # (>= 1) depth pixels of the current frame used
    reloc_voxel: 0.02  # (> 0) m, the voxel of the final ICP (correspondences within 2 voxels) ...
    reloc_min_fitness: 0.85  # (>= 0, <= 1) ... whose fitness must reach this to accept the answer
    reloc_attempts: 3  # (>= 0) swarms (seeds seed, seed+1, ...) tried before giving up
    reloc_radius: 6.0  # (>= 0) m; the map is cropped to this around the last pose (0: not cropped)
    reloc_rotation_bound: 3.141592653589793  # (> 0, <= 3.14159) rad, the swarm's rotation search range
    reloc_translation_bound: 0.3  # (> 0) fraction of the map's diagonal, per axis
    restart_after_lost: 5  # (>= 0) after this many lost frames in a row, a new keyframe at the prior (or the last pose) starts tracking again; 0: stay lost until relocalization or reset()
    motion_model: constant-velocity  # prediction without a prior; or "static"
    seed: 0  # (>= 0) OpenCV's RANSAC and the PSO are seeded from it
  fusion:  # The visual odometry's pose as an EKF update (with an IMU).
    r_trans_floor: 0.002  # (> 0) m, smallest standard deviation of a visual position update
    r_rot_floor_deg: 0.1  # (> 0) deg
    r_scale: 1.0  # (> 0) R = floor^2 + r_scale * inv(information)
  backend:  # The RGB-D back end (mapping/rgbd_backend.py ``RgbdBackendParams``): ORB places, PnP + ICP loops.
    keyframe_voxel: 0.02  # (> 0) m, the stored depth cloud of a keyframe
    keyframe_max_depth: 4.0  # (> 0) m, depth beyond this is not stored
    odom_sigma_trans_per_m: 0.01  # (>= 0) odometry edges: sigma grows with sqrt(distance) ...
    odom_sigma_rot_deg_per_m: 0.3  # (>= 0)
    odom_sigma_trans_floor: 0.002  # (> 0) ... from these floors (m, deg)
    odom_sigma_rot_floor_deg: 0.1  # (> 0)
    nfeatures: 1000  # (>= 1) ORB keypoints of a keyframe's place descriptor
    fast_threshold: 20  # (>= 0, <= 255)
    ratio: 0.75  # (> 0, <= 1) Lowe's ratio test of place matching
    min_separation: 10  # (>= 1) keyframes between a loop's ends
    top_k: 3  # (>= 1) candidates verified per keyframe, most matches first
    min_matches: 40  # (>= 1) descriptor matches for a keyframe to be a candidate
    pnp_reprojection_px: 3.0  # (> 0)
    min_inliers: 30  # (>= 1)
    min_inlier_ratio: 0.25  # (>= 0, <= 1)
    icp_distance: 0.05  # (> 0) m, correspondence distance of the refining ICP
    verify_distance: 0.02  # (> 0) m, the geometric check: points within this distance ...
    min_fitness: 0.5  # (> 0, <= 1) ... must be this fraction of the keyframe's depth cloud ...
    max_rmse: 0.012  # (> 0) ... at this RMS distance (m) at most
    max_correction_m: 0.3  # (>= 0) a loop may move the estimate this far ...
    correction_per_m: 0.05  # (>= 0) ... plus this per metre travelled since the candidate
    max_correction_deg: 10.0  # (>= 0)
    info_scale: 0.1  # (> 0) multiplies the loop edges' information
    rmse_floor: 0.003  # (> 0) m, the smallest residual sigma the information is scaled by
    loop_kernel: cauchy  # cauchy | huber | null
    loop_kernel_scale: 3.0  # (> 0)
    cooldown: 2  # (>= 0) keyframes without loop search after an accepted loop
    map_rebuild_distance: 0.02  # (> 0) m: the TSDF is re-integrated when a keyframe moved this far
    min_cloud_points: 100  # (>= 1) a keyframe with a smaller depth cloud takes no part in loops
    enabled: true
  tsdf:  # The TSDF (mapping/tsdf.py ``TsdfParams``, Open3D VoxelBlockGrid).
    voxel_length: 0.01  # (> 0)
    sdf_trunc: 0.04  # (> 0)
    depth_max: 4.0  # (> 0)
    block_resolution: 8  # (>= 1) Voxels per block edge. 8 measured faster than Open3D's default 16 (fewer empty voxels in the frustum's blocks).
    initial_blocks: 8192  # (>= 1) Blocks allocated up front (20 bytes a voxel: 8,192 blocks of 8^3 are 84 MB). The hash map doubles when full, and that rehash stalls one integration (0.3-0.9 s at 12k blocks), so size it for the scene: the ICL-NUIM living-room sequence fills 4,244 blocks at 1 cm.
    min_observations: 1  # (>= 1) A voxel is part of the extracted surface when at least this many frames observed it.
    keyframe_codec: compressed
    jpeg_quality: 95  # (>= 1, <= 100)
occupancy:  # 2-D occupancy grids of LiDAR maps (mapping/occupancy.py ``OccupancyParams``) and A* planning on them.
  resolution: 0.1  # (> 0) m, cell side
  height_min: 0.2  # (>= 0) m above the local ground: map points from this height ...
  height_max: 2.0  # (> 0) m ... to this one occupy their cell (the robot's height band)
  min_points: 1  # (>= 1) map points in the band that make a cell occupied
  ground_tile: 1.0  # (> 0) m, tiles of the local ground estimate
  ground_quantile: 0.05  # (>= 0, <= 1) the ground of a tile: this quantile of its points' z
  free_range: 30.0  # (> 0) m, rays clear cells up to this horizontal range from their source
  azimuth_bins: 720  # (>= 1) rays are traced per azimuth bin (720: 0.5 degrees)
  point_radius: 0.15  # (>= 0) m, a point in the band stops the rays passing this close (points are a voxel apart)
  ray_spacing: 2.0  # (> 0) m, trajectory-only input: one ray source per this much travel
  robot_radius: 0.3  # (>= 0) m, planning inflates obstacles by this plus one cell
  unknown_blocked: true  # planning: unknown cells are obstacles (inflated like occupied ones)
  goal_tolerance: 1.0  # (>= 0) m, experiment table1: a blocked start or goal moves to the nearest free cell within this
  margin: 2.0  # (>= 0) m of grid around the map's extent
evaluation:  # ATE/RPE as evo computes them.
  max_time_diff: 0.01  # (>= 0) s, TUM association (evo's default)
  rpe_delta: 1  # (>= 1) frames
simulator:  # flockmap simulate: seeded worlds with ground truth.
  size: 50  # m, world side: 50 | 100 | 150 (the paper's three map scales)
  seed: 0  # (>= 0)
  repetitive: false  # true: identical blocks and street furniture on a regular grid (place-recognition stress test)
  rate_hz: 10.0  # (> 0)
  stationary_s: 1.0  # (>= 0) the robot stands still first (IMU alignment), then accelerates
  speed_m_s: null  # (> 0) null: 5, 7 or 9 m/s for the 50, 100 and 150 m worlds
  motion_distortion: false  # true: rolling sweeps (each column from its own time's pose) and per-point times
  dynamic: 0.0  # (>= 0, <= 1) about this fraction of LiDAR returns hit moving cars and pedestrians (0: none)
  laps: 1  # (>= 1) drive the closed tour this many times without stopping (the map stays, the distance grows)
  lidar:  # The simulated spinning LiDAR.
    beams: 32  # (>= 1)
    columns: 1024  # (>= 1)
    fov_up_deg: 15.0  # (>= -90, <= 90)
    fov_down_deg: -15.0  # (>= -90, <= 90)
    max_range: 80.0  # (> 0)
    range_noise_sigma: 0.02  # (>= 0) m, Gaussian
    mount_height: 1.8  # (> 0) m above the ground
  imu:  # The simulated IMU: ``ImuNoise``'s densities (fusion/imu.py), its rate and initial biases.
    accel_noise_density: 0.002  # (>= 0) m/s^2/sqrt(Hz)
    gyro_noise_density: 0.00024  # (>= 0) rad/s/sqrt(Hz)
    accel_bias_random_walk: 0.0003  # (>= 0) m/s^3/sqrt(Hz)
    gyro_bias_random_walk: 2.0e-05  # (>= 0) rad/s^2/sqrt(Hz)
    rate_hz: 200.0  # (> 0)
    accel_bias_initial_sigma: 0.05  # (>= 0) m/s^2
    gyro_bias_initial_sigma: 0.003  # (>= 0) rad/s
  rgbd:  # flockmap simulate --sensor rgbd: a handheld RGB-D camera (+ the IMU) in a room.
    width: 640  # (>= 1) px; the intrinsics are for this size (--width/--height rescale them)
    height: 480  # (>= 1)
    fx: 525.0  # (> 0) px, PrimeSense / Kinect v1 (CameraIntrinsics.primesense)
    fy: 525.0  # (> 0)
    cx: 319.5  # (>= 0)
    cy: 239.5  # (>= 0)
    rate_hz: 30.0  # (> 0)
    duration_s: null  # (> 0) s; null: the whole loop, back at rest at the start (a loop closure)
    speed_m_s: 0.6  # (> 0) nominal speed along the loop (the actual speed varies by about +-25%)
    depth_scale: 5000.0  # (> 0) depth PNG units per metre (TUM)
    depth_min: 0.3  # (> 0) m, nearer reads invalid (0)
    depth_max: 6.0  # (> 0) m, farther reads invalid (0)
    depth_sigma_a: 0.0012  # (>= 0) m: axial depth noise sigma(z) = a + b (z - c)^2 (Nguyen et al. 2012, Kinect)
    depth_sigma_b: 0.0019  # (>= 0) 1/m
    depth_sigma_c: 0.4  # (>= 0) m
    edge_dropout: 0.5  # (>= 0, <= 1) probability that a pixel at a depth discontinuity reads invalid
    color_noise_sigma: 2.0  # (>= 0) grey levels, Gaussian per channel
