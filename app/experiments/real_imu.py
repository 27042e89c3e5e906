"""``flockmap experiment real-imu``: flockmap's EKF fusing a real IMU with a stand-in odometry.

The odometry is the ground truth sampled at ``pose_rate_hz`` plus seeded noise (``pose_noise_m``
per axis on the position, in the world frame; ``rot_noise_deg`` per axis on the orientation, a
right perturbation: the filter's own error convention). The filter (:class:`flockmap.fusion.ekf.PoseEkf`,
the config's ``ekf`` section; adaptive R when ``ekf.adaptive_r``) predicts through the real IMU
samples between two measurements and updates with each measurement, whose R is the injected noise.

It starts at the first measurement with nothing known: orientation and position from that
(noisy) measurement, velocity 0 +- :data:`INIT_SIGMA_V`, both biases 0 (+- :data:`INIT_SIGMA_BG`,
:data:`INIT_SIGMA_BA`): no static alignment, so the biases it reports are the filter's own.

Frames: the ground truth is ``T_world_body``; the IMU is ``T_body_imu`` from the EuRoC
``sensor.yaml`` beside the IMU csv (``T_BS``; identity when there is none, as for EuRoC's imu0,
which *is* the body frame). The IMU noise densities come from the same file when present (the
config's ``ekf`` values win, as everywhere).

Results (``real_imu.json``): RPE (consecutive measurements, evo's definition) of the measurements
and of the filter's poses after each update, both against the ground truth; the final bias
estimates and their standard deviations; the NIS median (a consistent filter gives the chi-square
median, 5.35 for 6 dof); the EuRoC bias estimates when the ground truth is a EuRoC
``state_groundtruth`` csv; ``real_imu.png`` the bias estimates over time.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import yaml
from scipy.stats import chi2

from flockmap.config import FlockmapConfig, start_results_folder
from flockmap.datasets.imu_csv import read_imu_csv
from flockmap.errors import ConfigError, DatasetError
from flockmap.evaluation.metrics import evaluate
from flockmap.fusion.imu import ImuNoise
from flockmap.geometry import se3
from flockmap.io.atomic import atomic_write_figure, atomic_write_json
from flockmap.io.trajectory import Trajectory, read_euroc_biases, read_trajectory
from flockmap.mappers.common import ImuClock, make_filter

log = logging.getLogger(__name__)

INIT_SIGMA_V = 1.0  # m/s, initial velocity uncertainty
INIT_SIGMA_BG = 0.1  # rad/s: real gyro biases are a few hundredths
INIT_SIGMA_BA = 1.0  # m/s^2: real accelerometer biases reach tenths
#: the gyro bias has converged when it stays this close (rad/s, every axis) to its final value over
#: the last half of the run
CONVERGED_BG_RAD_S = 0.003


def read_euroc_sensor_yaml(imu_csv: Path) -> tuple[np.ndarray, ImuNoise | None, Path | None]:
    """``T_body_imu`` and the noise densities from the EuRoC ``sensor.yaml`` beside ``imu_csv``
    (identity and None without one)."""
    path = Path(imu_csv).parent / "sensor.yaml"
    if not path.is_file():
        return np.eye(4), None, None
    text = "\n".join(line for line in path.read_text().splitlines() if not line.startswith("%YAML"))
    try:
        meta = yaml.safe_load(text)
        T = np.array(meta["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
        noise = ImuNoise(float(meta["accelerometer_noise_density"]), float(meta["gyroscope_noise_density"]),
                         float(meta["accelerometer_random_walk"]), float(meta["gyroscope_random_walk"]))
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{path}: not a EuRoC IMU sensor.yaml (T_BS and the four noise densities): "
                           f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
    if not se3.is_rigid(T, atol=1e-4):
        raise DatasetError(f"{path}: T_BS is not a rigid transform")
    return T, noise, path


def _measurements(gt: Trajectory, t0: float, t1: float, rate_hz: float, sigma_p: float, sigma_rad: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, true poses (interpolated in the ground truth) and noisy poses at ``rate_hz``."""
    times = t0 + np.arange(int(np.floor((t1 - t0) * rate_hz + 1e-6)) + 1) / rate_hz
    j = np.clip(np.searchsorted(gt.timestamps, times, side="right") - 1, 0, len(gt) - 2)
    alpha = (times - gt.timestamps[j]) / (gt.timestamps[j + 1] - gt.timestamps[j])
    truth = se3.interpolate(gt.poses[j], gt.poses[j + 1], alpha)
    noisy = truth.copy()
    noisy[:, :3, 3] += rng.normal(0.0, sigma_p, (len(times), 3))
    noisy[:, :3, :3] = truth[:, :3, :3] @ se3.so3_exp_batch(rng.normal(0.0, sigma_rad, (len(times), 3)))
    return times, truth, noisy


def run_real_imu(imu_csv: str | Path, groundtruth: str | Path, cfg: FlockmapConfig, out_dir: str | Path, *,
                 pose_rate_hz: float = 10.0, pose_noise_m: float = 0.03, rot_noise_deg: float = 1.0, seed: int = 0,
                 start_s: float = 0.0, duration_s: float | None = None) -> dict:
    """Fuse ``imu_csv`` with noisy ground-truth poses; writes ``real_imu.json``, ``real_imu.png``
    and ``config.yaml`` into ``out_dir`` and returns the summary. ``start_s`` and ``duration_s``
    cut a slice, in seconds from the ground truth's first pose."""
    imu_csv, groundtruth, out_dir = Path(imu_csv), Path(groundtruth), Path(out_dir)
    if not (pose_rate_hz > 0 and pose_noise_m > 0 and rot_noise_deg > 0):
        raise ConfigError("--pose-rate, --pose-noise and --rot-noise-deg must be > 0")
    imu_file = read_imu_csv(imu_csv, cfg.dataset.imu_gap_factor)
    imu = imu_file.samples
    gt_body = read_trajectory(groundtruth)
    if gt_body.timestamps is None or len(gt_body) < 3:
        raise DatasetError(f"{groundtruth}: needs at least 3 timed poses")
    T_body_imu, noise, sensor_yaml = read_euroc_sensor_yaml(imu_csv)
    gt = Trajectory(gt_body.poses @ T_body_imu, gt_body.timestamps)  # T_world_imu

    t0 = max(float(gt.timestamps[0]), float(imu.t[0])) + start_s
    t1 = min(float(gt.timestamps[-1]), float(imu.t[-1]))
    if duration_s is not None:
        t1 = min(t1, t0 + duration_s)
    if t1 - t0 < 3.0 / pose_rate_hz:
        raise DatasetError(f"{imu_csv} and {groundtruth} overlap for {max(t1 - t0, 0.0):.3f} s after --start; "
                           "need at least three measurements (check that both use the same clock)")
    rng = np.random.default_rng(seed)
    sigma_rad = np.radians(rot_noise_deg)
    times, truth, meas = _measurements(gt, t0, t1, pose_rate_hz, pose_noise_m, sigma_rad, rng)
    R_meas = np.diag([pose_noise_m**2] * 3 + [sigma_rad**2] * 3)

    ekf = make_filter(cfg, True, noise)
    clock = ImuClock(cfg.dataset.imu_gap_factor, imu_file.rate_hz)
    ekf.initialize(times[0], meas[0], v_world=np.zeros(3), sigma_p=pose_noise_m, sigma_v=INIT_SIGMA_V,
                   sigma_rollpitch_rad=sigma_rad, sigma_yaw_rad=sigma_rad, sigma_ba=INIT_SIGMA_BA,
                   sigma_bg=INIT_SIGMA_BG)
    fused, nis, bg, ba, sig_bg = [meas[0]], [], [ekf.bg.copy()], [ekf.ba.copy()], [np.sqrt(np.diag(ekf.P)[12:15])]
    rejected = downweighted = 0
    for k in range(1, len(times)):
        ekf.predict(imu.between(times[k - 1], times[k]), times[k], max_imu_gap=clock.max_gap)
        outcome = ekf.update(meas[k], R_meas)
        nis.append(outcome.nis)
        rejected += int(not outcome.accepted)
        downweighted += int(outcome.downweighted)
        fused.append(ekf.T_world_imu)
        bg.append(ekf.bg.copy())
        ba.append(ekf.ba.copy())
        sig_bg.append(np.sqrt(np.diag(ekf.P)[12:15]))
    bg, ba, sig_bg = np.array(bg), np.array(ba), np.array(sig_bg)

    ref = Trajectory(truth, times)
    ev_meas, ev_fused = evaluate(ref, Trajectory(meas, times)), evaluate(ref, Trajectory(np.array(fused), times))
    last_half = times >= times[0] + 0.5 * (times[-1] - times[0])
    spread = float(np.max(np.abs(bg[last_half] - bg[-1])))
    summary = {
        "imu": str(imu_csv), "groundtruth": str(groundtruth), "sensor_yaml": None if sensor_yaml is None else str(sensor_yaml),
        "seed": seed, "pose_rate_hz": pose_rate_hz, "pose_noise_m": pose_noise_m, "rot_noise_deg": rot_noise_deg,
        "start_s": float(times[0] - gt.timestamps[0]), "duration_s": float(times[-1] - times[0]),
        "updates": len(times) - 1, "rejected": rejected, "downweighted": downweighted, "imu_rate_hz": imu_file.rate_hz,
        "rpe_trans_rmse_m": {"measurements": ev_meas.rpe_trans_rmse, "fused": ev_fused.rpe_trans_rmse},
        "rpe_rot_rmse_deg": {"measurements": ev_meas.rpe_rot_rmse_deg, "fused": ev_fused.rpe_rot_rmse_deg},
        "ate_rmse_m": {"measurements": ev_meas.ate.rmse, "fused": ev_fused.ate.rmse},
        "gyro_bias_rad_s": bg[-1].tolist(), "accel_bias_m_s2": ba[-1].tolist(),
        "gyro_bias_sigma_rad_s": sig_bg[-1].tolist(),
        "gyro_bias_last_half_spread_rad_s": spread,
        "gyro_bias_converged": spread <= CONVERGED_BG_RAD_S,
        "nis_median": float(np.median(nis)), "nis_median_expected": float(chi2.ppf(0.5, 6)),
        "fused_rpe_at_most_half": bool(ev_fused.rpe_trans_rmse <= 0.5 * ev_meas.rpe_trans_rmse),
    }
    ref_bias = read_euroc_biases(groundtruth)
    if ref_bias is not None:
        t_b, bg_ref, ba_ref = ref_bias
        i = int(np.clip(np.searchsorted(t_b, times[-1]), 0, len(t_b) - 1))
        summary["euroc_bias"] = {"t_s": float(t_b[i] - gt.timestamps[0]), "gyro_bias_rad_s": bg_ref[i].tolist(),
                                 "accel_bias_m_s2": ba_ref[i].tolist()}
    else:
        summary["euroc_bias"] = None
        log.info("%s has no bias columns (only EuRoC's state_groundtruth csv has them): no reference biases",
                 groundtruth)
    start_results_folder(out_dir, cfg)
    _plot(times - gt.timestamps[0], bg, ba, sig_bg, ref_bias, gt.timestamps[0], out_dir / "real_imu.png")
    atomic_write_json(out_dir / "real_imu.json", summary)
    return summary


def _plot(t: np.ndarray, bg: np.ndarray, ba: np.ndarray, sig_bg: np.ndarray, ref_bias, t_origin: float,
          path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), dpi=110, sharex=True)
    colors = ("tab:red", "tab:green", "tab:blue")
    for ax, est, name, unit, col in ((axes[0], bg, "gyro bias", "rad/s", 1), (axes[1], ba, "accel bias", "m/s$^2$", 2)):
        for c, axis in enumerate("xyz"):
            ax.plot(t, est[:, c], color=colors[c], lw=1.2, label=f"{axis} (flockmap EKF)")
            if col == 1:
                ax.fill_between(t, est[:, c] - sig_bg[:, c], est[:, c] + sig_bg[:, c], color=colors[c], alpha=0.15)
            if ref_bias is not None:
                ax.plot(ref_bias[0] - t_origin, ref_bias[col][:, c], color=colors[c], ls="--", lw=1,
                        label=f"{axis} (EuRoC)")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2 if ref_bias is not None else 3, loc="upper right")
    axes[1].set_xlabel("time since the first ground-truth pose [s]")
    axes[0].set_title("IMU bias estimates (shaded: the gyro bias' 1-sigma)")
    if ref_bias is not None:
        axes[0].set_xlim(t[0], t[-1])
    atomic_write_figure(fig, path)
