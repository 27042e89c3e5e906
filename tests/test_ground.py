"""The ground as a height/roll/pitch measurement: segmentation, the height map, the correction, the EKF update."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flockmap.config import load_config
from flockmap.fusion.ekf import EkfParams, PoseEkf
from flockmap.fusion.imu import ImuNoise
from flockmap.geometry import se3
from flockmap.mapping.ground_map import GroundHeightMap
from flockmap.registration.ground import GroundParams, ground_alignment, ground_returns
from flockmap.simulator import simulate
from flockmap.simulator.writer import read_scan

P = GroundParams()


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ground") / "sim"
    cfg = load_config(overrides={"simulator": {"seed": 3}}).simulator
    simulate(cfg, out, max_frames=40, progress=False)
    return out


def _scan_world(sim: Path, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(points in the LiDAR frame, T_world_lidar) of scan k, ground truth."""
    gt = np.loadtxt(sim / "groundtruth.txt", comments="#")
    return read_scan(sim / "scans" / f"{k:06d}.bin")[:, :3].astype(np.float64), \
        se3.from_quat_translation(gt[k, 4:8], gt[k, 1:4])


def test_ground_returns_are_the_simulated_ground_and_nothing_standing(sim):
    pts, T = _scan_world(sim, 30)
    world = se3.transform_points(T, pts)
    mask = ground_returns(world, T[:3, 3], P)
    assert mask.sum() > 2000
    assert np.abs(world[mask, 2]).max() < P.plane_threshold + 0.02  # the simulator's ground is z = 0
    r = np.hypot(*(world[:, :2] - T[:2, 3]).T)
    truly = (np.abs(world[:, 2]) < 0.03) & (r >= P.min_range) & (r <= P.max_range)
    assert mask[truly].mean() > 0.95
    # a wall (everything above 0.3 m) is never ground
    assert not mask[world[:, 2] > 0.3].any()


def test_ground_returns_refuse_a_plane_steeper_than_max_tilt():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-20, 20, size=(5000, 2))
    slope = np.tan(np.radians(20.0))
    pts = np.column_stack([xy, -2.0 + slope * xy[:, 0]])
    assert not ground_returns(pts, np.zeros(3), P).any()
    gentle = np.column_stack([xy, -2.0 + np.tan(np.radians(4.0)) * xy[:, 0]])
    assert ground_returns(gentle, np.zeros(3), P).mean() > 0.5


def test_height_map_keeps_its_first_observations_and_forgets_far_cells():
    m = GroundHeightMap(1.0, max_observations=2, radius=10.0)
    at = lambda z, x=0.5: np.array([[x, 0.5, z], [x, 0.6, z]])  # noqa: E731
    m.insert(at(0.0))
    m.insert(at(0.2))
    m.insert(at(5.0))  # a third scan: the cell has had its two
    h, known = m.heights(np.array([[0.5, 0.5], [3.5, 0.5]]))
    assert known.tolist() == [True, False] and h[0] == pytest.approx(0.1)
    m.insert(at(1.0, x=30.5))
    assert len(m) == 2
    m.remove_far(np.array([0.0, 0.0]))
    assert len(m) == 1 and m.heights(np.array([[0.5, 0.5]]))[1][0]


@pytest.mark.parametrize("dz, roll_deg, pitch_deg", [(0.08, 0.0, 0.0), (0.0, 0.6, -0.4), (-0.05, -0.3, 0.5)])
def test_alignment_recovers_a_known_height_and_tilt_offset_on_simulated_scans(sim, dz, roll_deg, pitch_deg):
    ground_map = GroundHeightMap(P.cell_size, P.max_observations, P.map_radius)
    for k in range(20, 30):  # earlier scans at their true poses map the ground
        pts, T = _scan_world(sim, k)
        world = se3.transform_points(T, pts)
        ground_map.insert(world[ground_returns(world, T[:3, 3], P)])
    pts, T = _scan_world(sim, 34)
    # the filter's pose is off by a height and a world tilt about the sensor
    phi = np.radians([roll_deg, pitch_deg, 0.0])
    T_off = se3.make_T(se3.so3_exp(phi) @ T[:3, :3], T[:3, 3] + [0.0, 0.0, dz])
    world = se3.transform_points(T_off, pts)
    fix = ground_alignment(world[ground_returns(world, T_off[:3, 3], P)], T_off[:3, 3], ground_map, P)
    assert fix is not None and fix.points > 1000
    assert fix.delta[0] == pytest.approx(-dz, abs=3e-3)
    assert np.degrees(fix.delta[1:]) == pytest.approx(-np.array([roll_deg, pitch_deg]), abs=0.03)
    sig = np.sqrt(np.diag(fix.covariance))
    assert sig[0] >= P.height_floor and np.degrees(sig[1]) >= P.tilt_floor_deg


def test_alignment_needs_mapped_ground():
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-20, 20, size=(3000, 2)), np.zeros(3000)])
    assert ground_alignment(pts, np.zeros(3), GroundHeightMap(P.cell_size, P.max_observations, P.map_radius), P) is None


def test_subspace_update_corrects_only_the_measured_directions_and_gates_outliers():
    ekf = PoseEkf(EkfParams(ImuNoise(), 1.0, 3.0, 0.5, 0.999, 3), use_imu=False)
    ekf.initialize(0.0, se3.make_T(t=[1.0, 2.0, 0.3]), sigma_p=0.1)
    H = np.zeros((3, 6))
    H[0, 2] = 1.0
    H[1:3, 3:6] = ekf.R[0:2, :]
    R = np.diag([1e-4, np.radians(0.05) ** 2, np.radians(0.05) ** 2])
    delta = np.array([-0.3, np.radians(0.5), 0.0])  # the ground says: 0.3 m lower, rolled 0.5 deg
    out = ekf.update_subspace(delta, H, R)
    assert out.accepted
    assert ekf.p[2] == pytest.approx(0.0, abs=0.01)
    assert ekf.p[:2] == pytest.approx([1.0, 2.0], abs=1e-9)  # x, y are not measured
    roll = se3.so3_log(ekf.R)
    assert np.degrees(roll[0]) == pytest.approx(0.5, abs=0.1) and abs(roll[2]) < 1e-9
    assert not ekf.update_subspace(np.array([50.0, 0.0, 0.0]), H, R).accepted
    assert ekf.p[2] == pytest.approx(0.0, abs=0.01)


def test_mapper_fuses_the_ground_every_frame_and_stays_on_the_ground_truth(sim):
    """End to end: with ``ground.enabled`` the LiDAR mapper fuses the ground in (nearly) every frame
    and its trajectory stays within a few centimetres of the simulator's (a wrong sign or frame in
    the update would tilt or lift it by decimetres within these 40 frames)."""
    from flockmap.datasets.registry import open_dataset
    from flockmap.export.results import evaluate_against_gt
    from flockmap.pipeline import run_dataset

    cfg = load_config(overrides={"ground": {"enabled": True}})
    res = run_dataset(open_dataset(sim, cfg.dataset), cfg, progress=False)
    assert res.stats.ground_updates >= 35 and res.stats.ground_rejections <= 2
    ev = evaluate_against_gt(res.gt, res.trajectory, cfg)
    assert ev.ate.rmse < 0.03
