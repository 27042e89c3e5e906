"""One typed config tree. Defaults live in ``assets/default.yaml``; user YAML merges over it.

The models carry types and cross-field rules only, never default values, so the defaults have
one home. ``load_config(path)`` returns a validated :class:`FlockmapConfig`; ``dump_config``
writes the resolved tree (atomically) into a results folder.
"""

from __future__ import annotations

import copy
import dataclasses
import typing
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError, create_model, model_validator

from flockmap.errors import ConfigError
from flockmap.io.atomic import atomic_write_text
from flockmap.mapping.backend import BackendParams
from flockmap.mapping.rgbd_backend import RgbdBackendParams
from flockmap.mapping.tsdf import TsdfParams
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.errors import FlockmapError
from flockmap.registration.odometry import OdometryParams
from flockmap.registration.visual_odometry import VoParams


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DatasetConfig(_Strict):
    format: Literal["auto", "flockmap-sim", "flockmap-sim-rgbd", "kitti", "generic", "icl", "tum"]
    skip_bad_frames: bool
    allow_imu_gaps: bool
    imu_gap_factor: float
    kitti_sequence: str | None
    default_rate_hz: float
    depth_scale: float | None
    depth_max: float
    rgbd_rate_hz: float
    rgbd_cloud_stride: int

    @model_validator(mode="after")
    def _rgbd(self):
        if self.depth_scale is not None and self.depth_scale <= 0:
            raise ValueError("depth_scale must be > 0 (depth PNG units per metre) or null")
        if self.depth_max <= 0 or self.rgbd_rate_hz <= 0 or self.rgbd_cloud_stride < 1:
            raise ValueError("need depth_max > 0, rgbd_rate_hz > 0 and rgbd_cloud_stride >= 1")
        return self


class PreprocessConfig(_Strict):
    min_range: float
    max_range: float

    @model_validator(mode="after")
    def _ranges(self):
        if not 0.0 <= self.min_range < self.max_range:
            raise ValueError(f"need 0 <= min_range < max_range, got {self.min_range} and {self.max_range}")
        return self


def _fields_of(dataclass_type, exclude: tuple[str, ...] = ()) -> type[_Strict]:
    """A strict model with the fields (and types) of a library dataclass: one list of fields."""
    hints = typing.get_type_hints(dataclass_type)
    fields = {f.name: (hints[f.name], ...) for f in dataclasses.fields(dataclass_type) if f.name not in exclude}
    return create_model(f"_{dataclass_type.__name__}Fields", __base__=_Strict, **fields)


class OdometryConfig(_fields_of(OdometryParams, exclude=("min_range", "max_range"))):
    """``flockmap.registration.odometry.OdometryParams`` less the range crop (``preprocess``)."""

    @model_validator(mode="after")
    def _checks(self):
        if min(self.voxel_size, self.map_voxel_size, self.normal_radius) <= 0:
            raise ValueError("voxel_size, map_voxel_size and normal_radius must be > 0")
        if not self.threshold_min <= self.threshold_initial <= self.threshold_max:
            raise ValueError(
                "need threshold_min <= threshold_initial <= threshold_max, got "
                f"{self.threshold_min}, {self.threshold_initial}, {self.threshold_max}"
            )
        if self.normal_radius < self.map_voxel_size:
            raise ValueError("normal_radius must be at least map_voxel_size, or map normals are noise")
        if not 0.0 <= self.min_fitness <= 1.0:
            raise ValueError("min_fitness is a fraction in [0, 1]")
        return self


class EkfConfig(_Strict):
    use_imu: bool
    accel_noise_density: float | None
    gyro_noise_density: float | None
    accel_bias_random_walk: float | None
    gyro_bias_random_walk: float | None
    q_scale: float
    cv_accel_sigma: float
    cv_gyro_sigma: float
    r_trans_floor: float
    r_rot_floor_deg: float
    r_rmse_scale: float
    nis_gate_probability: float
    max_consecutive_rejections: int
    adaptive_r: bool
    adaptive_window: int

    @model_validator(mode="after")
    def _checks(self):
        if self.adaptive_window < 10:
            raise ValueError("adaptive_window must be at least 10 updates")
        if not 0.5 < self.nis_gate_probability < 1.0:
            raise ValueError("nis_gate_probability must be in (0.5, 1)")
        if self.r_trans_floor <= 0 or self.r_rot_floor_deg <= 0:
            raise ValueError("r_trans_floor and r_rot_floor_deg must be > 0")
        return self


class MapConfig(_Strict):
    voxel_size: float
    keyframe_distance: float
    keyframe_angle_deg: float


class BackendConfig(_fields_of(BackendParams)):
    """``flockmap.mapping.backend.BackendParams`` (every field) plus the on/off switch."""

    enabled: bool
    loop_kernel: Literal["cauchy", "huber"] | None

    @model_validator(mode="after")
    def _checks(self):
        if self.keyframe_distance <= 0 or self.keyframe_voxel <= 0:
            raise ValueError("keyframe_distance and keyframe_voxel must be > 0")
        if not 0.0 < self.loop_min_fitness <= 1.0:
            raise ValueError("loop_min_fitness is a fraction in (0, 1]")
        if self.loop_min_separation < 2:
            raise ValueError("loop_min_separation must be at least 2 keyframes")
        return self


class EvaluationConfig(_Strict):
    max_time_diff: float
    rpe_delta: int


class SimLidarConfig(_Strict):
    beams: int
    columns: int
    fov_up_deg: float
    fov_down_deg: float
    max_range: float
    range_noise_sigma: float
    mount_height: float

    @model_validator(mode="after")
    def _fov(self):
        if self.fov_down_deg >= self.fov_up_deg:
            raise ValueError("fov_down_deg must be below fov_up_deg")
        if self.beams < 1 or self.columns < 8:
            raise ValueError("need beams >= 1 and columns >= 8")
        return self


class SimImuConfig(_Strict):
    rate_hz: float
    accel_noise_density: float
    gyro_noise_density: float
    accel_bias_random_walk: float
    gyro_bias_random_walk: float
    accel_bias_initial_sigma: float
    gyro_bias_initial_sigma: float


class SimRgbdConfig(_fields_of(CameraIntrinsics)):
    """The camera's ``flockmap.geometry.camera.CameraIntrinsics`` (every field), its rate, noise and motion."""

    rate_hz: float
    duration_s: float | None
    speed_m_s: float
    depth_scale: float
    depth_min: float
    depth_max: float
    depth_sigma_a: float
    depth_sigma_b: float
    depth_sigma_c: float
    edge_dropout: float
    color_noise_sigma: float

    @model_validator(mode="after")
    def _checks(self):
        if self.width < 8 or self.height < 8 or min(self.fx, self.fy, self.rate_hz, self.depth_scale) <= 0:
            raise ValueError("need width, height >= 8 and fx, fy, rate_hz, depth_scale > 0")
        if not 0.0 < self.depth_min < self.depth_max <= 65535 / self.depth_scale:
            raise ValueError("need 0 < depth_min < depth_max <= 65535 / depth_scale (16-bit depth PNG)")
        if not 0.1 <= self.speed_m_s <= 2.0:
            raise ValueError("speed_m_s must be within [0.1, 2] m/s (handheld)")
        if self.duration_s is not None and self.duration_s <= 0:
            raise ValueError("duration_s must be > 0 or null (the whole loop)")
        if min(self.depth_sigma_a, self.depth_sigma_b, self.color_noise_sigma) < 0 or not 0 <= self.edge_dropout <= 1:
            raise ValueError("noise sigmas must be >= 0 and edge_dropout within [0, 1]")
        return self


class SimulatorConfig(_Strict):
    size: Literal[50, 100, 150]
    seed: int
    repetitive: bool
    rate_hz: float
    stationary_s: float
    speed_m_s: float | None
    lidar: SimLidarConfig
    imu: SimImuConfig
    rgbd: SimRgbdConfig

    @model_validator(mode="after")
    def _rates(self):
        if self.imu.rate_hz < 2 * self.rate_hz:
            raise ValueError("simulator.imu.rate_hz must be at least twice simulator.rate_hz")
        if self.imu.rate_hz < 2 * self.rgbd.rate_hz:
            raise ValueError("simulator.imu.rate_hz must be at least twice simulator.rgbd.rate_hz")
        if self.speed_m_s is not None and not 0.5 <= self.speed_m_s <= 15.0:
            raise ValueError("simulator.speed_m_s must be within [0.5, 15] m/s")
        return self


def _checked_by(dataclass_type):
    """A strict model of a library dataclass whose own checks (``__post_init__``) validate it."""

    class _Checked(_fields_of(dataclass_type)):
        @model_validator(mode="after")
        def _library_checks(self):
            try:
                dataclass_type(**{f.name: getattr(self, f.name) for f in dataclasses.fields(dataclass_type)})
            except FlockmapError as exc:
                raise ValueError(str(exc)) from None
            return self

    _Checked.__name__ = f"{dataclass_type.__name__}Config"
    return _Checked


class VoConfig(_checked_by(VoParams)):
    """``flockmap.registration.visual_odometry.VoParams``: ORB, matching, PnP, refinement, keyframes, fallback."""


class TsdfConfig(_checked_by(TsdfParams)):
    """``flockmap.mapping.tsdf.TsdfParams``."""


class RgbdBackendConfig(_checked_by(RgbdBackendParams)):
    """``flockmap.mapping.rgbd_backend.RgbdBackendParams`` plus the on/off switch."""

    enabled: bool
    loop_kernel: Literal["cauchy", "huber"] | None


class RgbdFusionConfig(_Strict):
    r_trans_floor: float
    r_rot_floor_deg: float
    r_scale: float

    @model_validator(mode="after")
    def _checks(self):
        if min(self.r_trans_floor, self.r_rot_floor_deg, self.r_scale) <= 0:
            raise ValueError("r_trans_floor, r_rot_floor_deg and r_scale must be > 0")
        return self


class RgbdConfig(_Strict):
    vo: VoConfig
    fusion: RgbdFusionConfig
    backend: RgbdBackendConfig
    tsdf: TsdfConfig


class FlockmapConfig(_Strict):
    dataset: DatasetConfig
    preprocess: PreprocessConfig
    odometry: OdometryConfig
    ekf: EkfConfig
    map: MapConfig
    backend: BackendConfig
    rgbd: RgbdConfig
    evaluation: EvaluationConfig
    simulator: SimulatorConfig

    @model_validator(mode="after")
    def _cross(self):
        if self.odometry.local_map_radius < self.odometry.threshold_max:
            raise ValueError("odometry.local_map_radius must exceed odometry.threshold_max")
        return self


def default_config_dict() -> dict[str, Any]:
    text = resources.files("flockmap.assets").joinpath("default.yaml").read_text()
    return yaml.safe_load(text)


def _merge(base: dict, over: dict, where: str = "") -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value, f"{where}{key}.")
        else:
            out[key] = value
    return out


def build_config(overrides: dict[str, Any] | None = None, source: str = "<overrides>") -> FlockmapConfig:
    """Merge ``overrides`` over the defaults and validate; errors name ``source`` and the key."""
    merged = _merge(default_config_dict(), overrides or {})
    try:
        return FlockmapConfig.model_validate(merged)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            problems.append(f"{loc}: {err['msg']}")
        raise ConfigError(f"{source}: invalid config: " + "; ".join(problems)) from None


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> FlockmapConfig:
    """Defaults, then the YAML file at ``path`` (if any), then ``overrides`` (from CLI flags)."""
    user: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        path = Path(path)
        source = str(path)
        if not path.is_file():
            raise ConfigError(f"{path}: config file not found")
        try:
            user = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
        if not isinstance(user, dict):
            raise ConfigError(f"{path}: a config file must hold a mapping at the top level")
    if overrides:
        user = _merge(user, overrides)
    return build_config(user, source)


def config_to_dict(cfg: FlockmapConfig) -> dict[str, Any]:
    return cfg.model_dump(mode="json")


def dump_config(cfg: FlockmapConfig, path: str | Path) -> Path:
    """Write the resolved config as YAML, atomically. It loads back to an equal config."""
    return atomic_write_text(Path(path), yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
