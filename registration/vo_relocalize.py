"""Relocalization of a lost visual odometry: PSO->ICP of the frame's depth cloud against the caller's map."""

from __future__ import annotations

import numpy as np

from flockmap.errors import FlockmapError
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.registration.depth_maps import depth_points
from flockmap.registration.registrars import RegistrationParams, diagonal, register
from flockmap.registration.vo_params import VoParams


def relocalize(depth: np.ndarray, T_world_guess: np.ndarray, map_points: np.ndarray | None,
               cam: CameraIntrinsics, params: VoParams):
    """PSO->ICP of the depth cloud against ``map_points`` (Nx3, world) from the last pose (or the prior).

    The map is first cropped to ``reloc_radius`` around the guessed camera position (a big map
    holds many look-alike walls, and the swarm's translation box is centred on the clouds'
    centroids). ``reloc_attempts`` swarms with different seeds each end in a fine ICP
    (``reloc_voxel``); the best fine fitness must reach ``reloc_min_fitness``: in a room of
    planes, a pose 90 degrees off still fits floor and ceiling, so the bar is high (measured:
    right answers 0.90-1.00, wrong ones up to 0.71 on the synthetic room of the tests).
    Returns (T_world_camera, information, rmse, fitness) or the reason it failed; the
    information is that of ``T_world_camera`` over a right perturbation, divided by
    ``information_scale`` and whitened by the ICP RMSE.
    """
    p = params
    target = map_points
    if target is None or len(target) < 10:
        return "relocalization: no map"
    target = np.asarray(target, dtype=np.float64)
    if p.reloc_radius > 0:
        near = np.einsum("ij,ij->i", target - T_world_guess[:3, 3], target - T_world_guess[:3, 3]) <= p.reloc_radius**2
        target = target[near]
        if len(target) < 100:
            return f"relocalization: fewer than 100 map points within {p.reloc_radius} m of the last pose"
    source = depth_points(depth, cam, p.reloc_stride, p.min_depth, p.max_depth)
    if len(source) < 50:
        return "relocalization: too little valid depth"
    coarse = RegistrationParams(rotation_bound=p.reloc_rotation_bound, translation_bound=p.reloc_translation_bound)
    fine = RegistrationParams(icp_voxel=p.reloc_voxel / diagonal(target), icp_iterations=30,
                              icp_max_correspondence=2.0)
    best = None
    for attempt in range(p.reloc_attempts):
        try:
            res = register("pso-icp", source, target, coarse, T_init=T_world_guess, seed=p.seed + attempt)
            if not res.converged:
                continue
            # the verdict comes from a fine ICP from the swarm's answer: the swarm's own ICP
            # runs at 1/50 of the map's diagonal, where a wall fits many walls
            res = register("icp", source, target, fine, T_init=res.T_target_source)
        except FlockmapError:
            continue
        if best is None or res.fitness > best.fitness:
            best = res
        if best.fitness >= 0.97:
            break
    if best is None:
        return "relocalization: PSO->ICP failed"
    if best.fitness < p.reloc_min_fitness:
        return (f"relocalization: fine ICP fitness {best.fitness:.2f} below {p.reloc_min_fitness:.2f} "
                f"(within {2 * p.reloc_voxel:.3f} m)")
    res = best
    info = res.information / p.information_scale
    rmse = max(res.inlier_rmse, 1e-4)
    return res.T_target_source, 0.5 * (info + info.T) / rmse**2, res.inlier_rmse, res.fitness
