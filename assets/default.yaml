# flockmap defaults: the single source of every default value. A user config is merged over
# this file key by key, then validated by app.config.FlockmapConfig (unknown keys are errors).
dataset:
  format: auto              # auto | flockmap-sim | flockmap-sim-rgbd | kitti | generic | icl | tum
  skip_bad_frames: false    # true: skip unreadable/empty/non-finite scans with a warning each
  allow_imu_gaps: false     # true: run through IMU gaps, predicting with constant velocity
  imu_gap_factor: 10.0      # a gap is an IMU interval longer than this many nominal periods
  kitti_sequence: null      # pick a sequence when a KITTI root holds several
  default_rate_hz: 10.0     # generic folders with no timestamps at all
  depth_scale: null         # RGB-D depth PNG units per metre; null: the format's (icl 1000, tum 5000, flockmap-sim-rgbd meta.yaml)
  depth_max: 4.0            # m, RGB-D depth beyond this is invalid (0 in Frame.depth, not in Frame.points)
  rgbd_rate_hz: 30.0        # icl: frame k at t = k / rgbd_rate_hz (the layout has no timestamps)
  rgbd_cloud_stride: 4      # RGB-D Frame.points: every stride-th depth pixel in both directions, back-projected

preprocess:
  min_range: 1.0            # m, drop returns closer than this (the vehicle itself)
  max_range: 80.0           # m

odometry:
  voxel_size: 1.0           # m, downsampling of the scan that is registered
  map_voxel_size: 0.8       # m, one point per voxel in the local map
  local_map_radius: 80.0    # m, map points kept around the sensor
  normal_radius: 1.6        # m, normals of map points come from the scan they were added with
  normal_max_nn: 20
  icp_max_iterations: 30
  icp_relative_rmse: 1.0e-4
  threshold_initial: 2.0    # m, correspondence distance before motion statistics exist
  threshold_min: 0.3        # m
  threshold_max: 5.0        # m
  threshold_sigma_scale: 3.0  # threshold = scale * sigma of recent prediction errors
  min_fitness: 0.3          # below this fraction of matched points a registration is a failure

ekf:
  use_imu: true             # false: constant-velocity model even when the data has an IMU
  accel_noise_density: null  # null: from the dataset's metadata, else the MEMS defaults below
  gyro_noise_density: null
  accel_bias_random_walk: null
  gyro_bias_random_walk: null
  q_scale: 5.0              # multiplies the IMU noise densities in the filter (unmodelled effects)
  cv_accel_sigma: 3.0       # m/s^2/sqrt(Hz), process noise of the constant-velocity model
  cv_gyro_sigma: 0.5        # rad/s/sqrt(Hz)
  r_trans_floor: 0.02       # m, smallest standard deviation of an odometry position update
  r_rot_floor_deg: 0.2      # deg, smallest standard deviation of an odometry rotation update
  r_rmse_scale: 1.0         # R = floor^2 + scale * rmse^2 * inv(information)
  nis_gate_probability: 0.999  # chi-square gate on the 6-dof innovation
  max_consecutive_rejections: 3  # then the filter re-anchors on the odometry pose
  adaptive_r: false         # innovation-based (windowed covariance matching) scaling of R
  adaptive_window: 30       # updates in the matching window

map:
  voxel_size: 0.2           # m, exported voxel point map (first point per voxel kept)
  keyframe_distance: 1.0    # m, a scan joins the exported map after this much travel ...
  keyframe_angle_deg: 10.0  # ... or this much rotation since the last scan that joined it

backend:
  enabled: true             # keyframes, loop closure (ICP / PSO->ICP verified), gtsam pose graph
  keyframe_distance: 2.0    # m: a keyframe after this much travel ...
  keyframe_angle_deg: 15.0  # ... or this much rotation ...
  keyframe_min_overlap: 0.5 # ... or when less than this fraction of the scan's voxels overlap the last keyframe's
  keyframe_overlap_voxel: 1.0  # m, voxel size of that overlap test
  keyframe_voxel: 0.2       # m, stored keyframe scans (loop verification, map rebuild)
  odom_sigma_trans_per_m: 0.01    # odometry edges: sigma grows with sqrt(distance) (m per sqrt m) ...
  odom_sigma_rot_deg_per_m: 0.05  # ... (deg per sqrt m) ...
  odom_sigma_trans_floor: 0.01    # ... from these floors (m)
  odom_sigma_rot_floor_deg: 0.05  # (deg)
  loop_min_separation: 20   # keyframes between a loop's ends
  loop_radius: 8.0          # m, proximity search radius ...
  loop_radius_per_m: 0.02   # ... growing by this per metre travelled since the candidate
  loop_max_rot_deg: 5.0     # a loop may correct the estimate's rotation by this much ...
  loop_rot_per_m_deg: 0.02  # ... plus this per metre travelled since the candidate
  loop_sc_max_distance: 0.15 # Scan Context distance of a descriptor candidate
  loop_sc_ratio: 0.8        # ... at most this fraction of the next-best other place's (a distinctive place)
  loop_verify_distance: 0.3 # m, geometric check after PSO->ICP: points within this distance ...
  loop_min_fitness: 0.5     # ... must be at least this fraction of the keyframe ...
  loop_max_rmse: 0.2        # ... with at most this RMS distance (m)
  loop_submap_half: 3       # keyframes each side of a candidate in its submap
  loop_info_scale: 0.01     # multiplies loop edges' information (thousands of correlated points are not that sure)
  loop_kernel: cauchy       # cauchy | huber | null
  loop_kernel_scale: 3.0    # robust kernel scale in sigmas (a true loop's residual is ~2.4)
  loop_cooldown: 3          # keyframes without loop search after an accepted loop
  loop_retry_after: 5       # keyframes before a rejected candidate's neighbourhood is tried again
  rmse_floor: 0.03          # m, the smallest residual sigma a loop's information is scaled by
  map_rebuild_distance: 0.2 # m: rebuild the voxel map when optimisation has moved a keyframe this far (one map voxel: less cannot show)

rgbd:                       # the RGB-D path: ORB visual odometry, EKF with the IMU, ORB loops, TSDF
  vo:                       # registration/visual_odometry.py (VoParams documents every key)
    nfeatures: 1000         # ORB keypoints per image (the paper's "ORB thresholds", with fast_threshold)
    fast_threshold: 20      # FAST corner threshold (grey levels)
    orb_scale_factor: 1.2
    orb_levels: 8
    grid: [1, 1]            # keypoint bucketing (rows, cols); [1, 1] = none
    ratio: 0.8              # Lowe's ratio test
    max_hamming: 80
    guided_radius_px: 0.0   # > 0: match only near the predicted position
    min_depth: 0.1          # m
    max_depth: 4.0          # m
    depth_edge: 0.03
    pnp_reprojection_px: 2.0  # PnP RANSAC inlier threshold
    pnp_iterations: 200
    pnp_confidence: 0.999
    min_inliers: 25         # fewer PnP inliers: Open3D RGB-D odometry fallback
    refinement: joint       # joint | icp | pnp-lm | none | o3d-rgbd | o3d-icp
    dense_stride: 8
    map_stride: 2
    dense_iterations: 6
    dense_max_distance: 0.05
    pixel_sigma_floor: 0.5
    depth_sigma_floor: 0.001
    information_scale: 100.0  # the measurement information is divided by this (correlated residuals)
    kf_min_inliers: 120     # a new keyframe below this many inliers ...
    kf_min_overlap: 0.7     # ... or this depth overlap with the keyframe ...
    kf_max_translation: 0.3 # ... or this far (m) ...
    kf_max_rotation_deg: 20.0  # ... or turned this much from it
    fallback_scale: 0.5
    fallback_iterations: [10, 5]
    fallback_depth_diff: 0.03
    fallback_min_overlap: 0.6
    fallback_max_rmse: 0.02
    fallback_icp_iterations: 15
    fallback_first_gate: 0.2
    fallback_prior_m: 0.01
    fallback_prior_deg: 0.5
    reloc_stride: 8         # relocalization (PSO->ICP against the map) when tracking is lost
    reloc_voxel: 0.02
    reloc_min_fitness: 0.85
    reloc_attempts: 3
    reloc_radius: 6.0
    reloc_rotation_bound: 3.141592653589793
    reloc_translation_bound: 0.3
    restart_after_lost: 5
    motion_model: constant-velocity
    seed: 0
  fusion:                   # the odometry's pose as an EKF update (with an IMU)
    r_trans_floor: 0.002    # m, smallest standard deviation of a visual position update
    r_rot_floor_deg: 0.1    # deg
    r_scale: 1.0            # R = floor^2 + r_scale * inv(information)
  backend:                  # mapping/rgbd_backend.py: ORB place recognition, PnP + ICP verification
    enabled: true
    keyframe_voxel: 0.02    # m, stored depth cloud of a keyframe
    keyframe_max_depth: 4.0
    odom_sigma_trans_per_m: 0.01
    odom_sigma_rot_deg_per_m: 0.3
    odom_sigma_trans_floor: 0.002
    odom_sigma_rot_floor_deg: 0.1
    nfeatures: 1000         # ORB keypoints of a keyframe's place descriptor
    fast_threshold: 20
    ratio: 0.75
    min_separation: 10      # keyframes between a loop's ends
    top_k: 3                # candidates verified per keyframe
    min_matches: 40         # descriptor matches for a candidate
    pnp_reprojection_px: 3.0
    min_inliers: 30
    min_inlier_ratio: 0.25
    icp_distance: 0.05      # m, refining ICP
    verify_distance: 0.02   # m, geometric check: fraction within ...
    min_fitness: 0.5        # ... at least this ...
    max_rmse: 0.012         # ... RMS at most this (m)
    max_correction_m: 0.3   # a loop may move the estimate this far ...
    correction_per_m: 0.05  # ... plus this per metre travelled
    max_correction_deg: 10.0
    info_scale: 0.1         # multiplies loop edges' information (0.01 left 1.4 of 3 deg drift on ICL; 0.1: 0.2)
    rmse_floor: 0.003
    loop_kernel: cauchy
    loop_kernel_scale: 3.0
    cooldown: 2
    map_rebuild_distance: 0.02  # m: re-integrate the TSDF when a keyframe moved this far
    min_cloud_points: 100   # keyframes with a smaller stored depth cloud take no part in loops
  tsdf:                     # mapping/tsdf.py (Open3D VoxelBlockGrid)
    voxel_length: 0.01      # m
    sdf_trunc: 0.04         # m
    depth_max: 4.0          # m
    block_resolution: 8
    initial_blocks: 8192
    min_observations: 1
    keyframe_codec: compressed  # compressed (PNG depth + JPEG colour) | raw
    jpeg_quality: 95

evaluation:
  max_time_diff: 0.01       # s, TUM association (evo's default)
  rpe_delta: 1              # frames

simulator:
  size: 50                  # m, world side: 50 | 100 | 150 (the paper's three map scales)
  seed: 0
  repetitive: false         # true: identical blocks and street furniture on a regular grid (place-recognition stress test)
  rate_hz: 10.0
  stationary_s: 1.0         # the robot stands still first (IMU alignment), then accelerates
  speed_m_s: null           # null: 5, 7 or 9 m/s for the 50, 100 and 150 m worlds
  lidar:
    beams: 32
    columns: 1024
    fov_up_deg: 15.0
    fov_down_deg: -15.0
    max_range: 80.0
    range_noise_sigma: 0.02   # m, Gaussian
    mount_height: 1.8         # m above the ground
  imu:
    rate_hz: 200.0
    accel_noise_density: 2.0e-3     # m/s^2/sqrt(Hz)
    gyro_noise_density: 2.4e-4      # rad/s/sqrt(Hz)
    accel_bias_random_walk: 3.0e-4  # m/s^3/sqrt(Hz)
    gyro_bias_random_walk: 2.0e-5   # rad/s^2/sqrt(Hz)
    accel_bias_initial_sigma: 0.05  # m/s^2
    gyro_bias_initial_sigma: 0.003  # rad/s
  rgbd:                     # flockmap simulate --sensor rgbd: a handheld RGB-D camera (+ the IMU above) in a room
    width: 640              # px; the intrinsics below are for this size (--width/--height rescale them)
    height: 480
    fx: 525.0               # px, PrimeSense / Kinect v1
    fy: 525.0
    cx: 319.5
    cy: 239.5
    rate_hz: 30.0
    duration_s: null        # s; null: the whole loop, back at rest at the start (a loop closure)
    speed_m_s: 0.6          # nominal speed along the loop (the actual speed varies by about +-25%)
    depth_scale: 5000.0     # depth PNG units per metre (TUM)
    depth_min: 0.3          # m, nearer reads invalid (0)
    depth_max: 6.0          # m, farther reads invalid (0)
    depth_sigma_a: 0.0012   # m: axial depth noise sigma(z) = a + b (z - c)^2 (Nguyen et al. 2012, Kinect)
    depth_sigma_b: 0.0019   # 1/m
    depth_sigma_c: 0.4      # m
    edge_dropout: 0.5       # probability that a pixel at a depth discontinuity reads invalid
    color_noise_sigma: 2.0  # grey levels, Gaussian per channel
