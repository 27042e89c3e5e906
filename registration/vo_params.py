"""Settings of the RGB-D visual odometry (:class:`VoParams`) and its error type.

Every field's trailing comment documents it (the default YAML is generated from them); the
module docstring of :mod:`flockmap.registration.visual_odometry` describes the algorithm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockmap.errors import FlockmapError
from flockmap.ranges import AboveOne, Byte, Count, Degrees, Fraction, HalfTurn, NonNegative, NonNegativeInt, Positive, PositiveFraction, Probability

MOTION_MODELS = ("constant-velocity", "static")


class VisualOdometryError(FlockmapError):
    """Visual odometry input is unusable: wrong image shapes or types, bad parameters."""


@dataclass(frozen=True)
class VoParams:
    """Visual odometry settings; lengths in metres, angles in degrees where the name says so.

    ``nfeatures`` and ``fast_threshold`` are the paper's "ORB thresholds" a tuner may search.
    """

    # --- ORB detection
    nfeatures: Count = 1000  # keypoints per image
    fast_threshold: Byte = 20  # FAST corner threshold (grey levels); lower finds more, weaker corners
    orb_scale_factor: AboveOne = 1.2  # pyramid decimation ratio
    orb_levels: Count = 8  # pyramid levels
    grid: tuple[Count, Count] = (1, 1)  # (rows, cols) bucketing of keypoints; (1, 1) = none
    # --- matching
    ratio: PositiveFraction = 0.8  # Lowe's ratio test on the two nearest Hamming distances
    max_hamming: NonNegativeInt = 80  # a match farther than this (of 256 bits) is rejected
    guided_radius_px: NonNegative = 0.0  # > 0: only match within this radius of the predicted position
    # --- depth
    min_depth: NonNegative = 0.1  # m; nearer (and 0) is invalid
    max_depth: Positive = 4.0  # m; farther is ignored
    depth_edge: Positive = 0.03  # a keypoint whose 5x5 depth spread exceeds this fraction of its depth
    #                           lies on an edge and gets no 3-D point
    # --- PnP
    pnp_reprojection_px: Positive = 2.0  # RANSAC inlier threshold
    pnp_iterations: Count = 200
    pnp_confidence: Probability = 0.999
    min_inliers: Count = 25  # fewer PnP inliers: the feature path failed, try the fallback
    # --- refinement
    dense_stride: Count = 8  # current-frame depth pixels used by the refinement: every n-th in x and y
    map_stride: Count = 2  # the keyframe's vertex/normal maps are at this stride
    dense_iterations: NonNegativeInt = 6
    dense_max_distance: Positive = 0.05  # m, point-to-point gate of the projective association
    pixel_sigma_floor: Positive = 0.5  # px, the reprojection noise never assumed below this
    depth_sigma_floor: Positive = 0.001  # m, the point-to-plane noise never assumed below this
    information_scale: Positive = 100.0  # every information is divided by this (see the module docstring)
    # --- keyframes
    kf_min_inliers: NonNegativeInt = 120  # fewer PnP inliers against the keyframe: this frame becomes one
    kf_min_overlap: Fraction = 0.7  # fraction of depth points associated with the keyframe
    kf_max_translation: Positive = 0.3  # m from the keyframe
    kf_max_rotation_deg: Degrees = 20.0
    # --- fallback: Open3D RGB-D odometry
    fallback_scale: PositiveFraction = 0.5  # images are resized by this for it (0.5: 320x240)
    fallback_iterations: tuple[Count, ...] = (10, 5)  # per pyramid level, coarse to fine
    fallback_depth_diff: Positive = 0.03  # Open3D's depth_diff_max (m)
    fallback_min_overlap: Fraction = 0.6  # a fallback pose explaining less of the depth fails ...
    fallback_max_rmse: Positive = 0.02  # ... and so does one with a larger point-to-plane RMS (m)
    fallback_icp_iterations: NonNegativeInt = 15  # the point-to-plane polish after Open3D ...
    fallback_first_gate: Positive = 0.2  # ... starts with this association gate (m), halving to dense_max_distance
    fallback_prior_m: Positive = 0.01  # the polish after Open3D is held to its answer by a prior this wide ...
    fallback_prior_deg: Positive = 0.5  # ... in translation and rotation (directions the depth does not fix)
    # --- relocalization: PSO->ICP against the caller's map
    reloc_stride: Count = 8  # depth pixels of the current frame used
    reloc_voxel: Positive = 0.02  # m, the voxel of the final ICP (correspondences within 2 voxels) ...
    reloc_min_fitness: Fraction = 0.85  # ... whose fitness must reach this to accept the answer
    reloc_attempts: NonNegativeInt = 3  # swarms (seeds seed, seed+1, ...) tried before giving up
    reloc_radius: NonNegative = 6.0  # m; the map is cropped to this around the last pose (0: not cropped)
    reloc_rotation_bound: HalfTurn = float(np.pi)  # rad, the swarm's rotation search range
    reloc_translation_bound: Positive = 0.3  # fraction of the map's diagonal, per axis
    restart_after_lost: NonNegativeInt = 5  # after this many lost frames in a row, a new keyframe at the prior
    #                              (or the last pose) starts tracking again; 0: stay lost until
    #                              relocalization or reset()
    # --- prediction
    motion_model: str = "constant-velocity"  # prediction without a prior; or "static"
    seed: NonNegativeInt = 0  # OpenCV's RANSAC and the PSO are seeded from it

    def __post_init__(self) -> None:
        if self.motion_model not in MOTION_MODELS:
            raise VisualOdometryError(f"unknown motion model {self.motion_model!r} (choose {', '.join(MOTION_MODELS)})")
        if self.nfeatures < 10 or not (0 <= self.fast_threshold <= 255):
            raise VisualOdometryError(f"ORB needs nfeatures >= 10 and 0 <= fast_threshold <= 255, "
                                      f"got {self.nfeatures}, {self.fast_threshold}")
        if not (0.0 < self.ratio <= 1.0):
            raise VisualOdometryError(f"the ratio test needs 0 < ratio <= 1, got {self.ratio}")
        if not (0.0 <= self.min_depth < self.max_depth):
            raise VisualOdometryError(f"need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if self.min_inliers < 6 or self.dense_stride < 1 or self.map_stride < 1 or self.reloc_stride < 1:
            raise VisualOdometryError("min_inliers must be >= 6 and the strides >= 1")
        if not (0.0 < self.fallback_scale <= 1.0) or not self.fallback_iterations:
            raise VisualOdometryError("fallback_scale must be in (0, 1] with at least one pyramid level")
        if self.information_scale <= 0:
            raise VisualOdometryError(f"information_scale must be > 0, got {self.information_scale}")
