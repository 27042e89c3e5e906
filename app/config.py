"""One typed config tree, with one source of defaults: the code.

Every setting is declared once, as ``name: type = default  # what it means``: in the library's own
parameter dataclass where one exists (``OdometryParams``, ``BackendParams``, ``VoParams``,
``RgbdBackendParams``, ``TsdfParams``, ``EkfParams``, ``ImuNoise``, ``CameraIntrinsics.primesense``),
whose sections here are generated from its fields, defaults and checks; else in the models below.
``assets/default.yaml`` is generated from this tree (``defaults_yaml()``, ``make defaults``), with
each declaration's comment; ``tests/test_config.py`` proves the shipped file is what the code says.

``load_config(path, overrides)`` validates a user YAML (and CLI overrides) over the defaults:
unknown keys, wrong types, NaN or infinite numbers and broken cross-field rules are one
:class:`ConfigError` naming the file and the key. A configured value is used as it is, never
swapped for a default. ``dump_config`` writes the resolved tree (atomically) into a results folder.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import re
import typing
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, model_validator

from flockmap.errors import ConfigError, FlockmapError
from flockmap.fusion.ekf import EkfParams
from flockmap.fusion.imu import ImuNoise
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.io.atomic import atomic_write_text
from flockmap.mapping.backend import BackendParams
from flockmap.mapping.occupancy import OccupancyParams
from flockmap.mapping.rgbd_backend import RgbdBackendParams
from flockmap.mapping.tsdf import TsdfParams
from flockmap.mapping.visibility import VisibilityParams
from flockmap.registration.ground import GroundParams
from flockmap.registration.odometry import OdometryParams
from flockmap.registration.vo_params import VoParams
from flockmap.ranges import AboveOne, Count, Degrees, Elevation, Fraction, NonNegative, NonNegativeInt, Positive, describe


class _Strict(BaseModel):
    # allow_inf_nan=False: a YAML `.nan` or `.inf` is an error, not a silent garbage run
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _default_of(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return Field(default_factory=f.default_factory)
    return ...


def _fields_of(dataclass_type, exclude: tuple[str, ...] = (), only: tuple[str, ...] | None = None,
               checked: bool = False) -> type[_Strict]:
    """A strict model with the fields, types and defaults of a library dataclass: one declaration.

    ``checked``: the dataclass's own ``__post_init__`` checks validate the section at load time
    (the section must then hold every field the dataclass needs).
    """
    hints = typing.get_type_hints(dataclass_type, include_extras=True)  # with the declared ranges
    chosen = [f for f in dataclasses.fields(dataclass_type)
              if f.name not in exclude and (only is None or f.name in only)]
    fields = {f.name: (hints[f.name], _default_of(f)) for f in chosen}
    model = create_model(f"_{dataclass_type.__name__}Fields", __base__=_Strict, __doc__=dataclass_type.__doc__, **fields)
    model.__source_class__ = dataclass_type  # where defaults_yaml() finds each field's comment
    if not checked:
        return model

    class _Checked(model):
        @model_validator(mode="after")
        def _library_checks(self):
            try:
                dataclass_type(**{f.name: getattr(self, f.name) for f in chosen})
            except FlockmapError as exc:
                raise ValueError(str(exc)) from None
            return self

    _Checked.__source_class__ = dataclass_type
    return _Checked


# ------------------------------------------------------------------------------------- sections


class DatasetConfig(_Strict):
    """Reading datasets (formats, tolerance of bad frames and IMU gaps, RGB-D depth)."""

    format: Literal["auto", "flockmap-sim", "flockmap-sim-rgbd", "kitti", "generic", "icl", "tum", "rosbag"] = "auto"  # auto | flockmap-sim | flockmap-sim-rgbd | kitti | generic | icl | tum | rosbag
    skip_bad_frames: bool = False  # true: skip unreadable/empty/non-finite scans with a warning each
    allow_imu_gaps: bool = False  # true: run through IMU gaps, predicting with constant velocity
    imu_gap_factor: AboveOne = 10.0  # a gap is an IMU interval longer than this many nominal periods
    scan_clock_window: NonNegativeInt = 100  # LiDAR scans in the clock fit that removes stamp jitter (below 3: stamps as given)
    kitti_sequence: str | None = None  # pick a sequence when a KITTI root holds several
    default_rate_hz: Positive = 10.0  # generic folders with no timestamps at all
    depth_scale: Positive | None = None  # RGB-D depth PNG units per metre; null: the format's (icl 1000, tum 5000, flockmap-sim-rgbd meta.yaml)
    depth_max: Positive = 4.0  # m, RGB-D depth beyond this is invalid (0 in Frame.depth, not in Frame.points)
    rgbd_rate_hz: Positive = 30.0  # icl: frame k at t = k / rgbd_rate_hz (the layout has no timestamps)
    rgbd_cloud_stride: Count = 4  # RGB-D Frame.points: every stride-th depth pixel in both directions, back-projected
    lidar_topic: str | None = None  # rosbag: the sensor_msgs/PointCloud2 topic; null: the bag's only one
    imu_topic: str | None = None  # rosbag: the sensor_msgs/Imu topic; null: the bag's only one (or no IMU)
    extrinsics: str | None = None  # a 4x4 T_imu_sensor text file that overrides the dataset's own (every format)
    start_frame: NonNegativeInt = 0  # skip this many frames at the start of the sequence (they are never read)
    imu_accel_scale: Positive = 1.0  # rosbag: multiplies the Imu accelerations (9.80665 for IMUs that report g, e.g. Livox)

    @model_validator(mode="after")
    def _rgbd(self):
        if self.depth_scale is not None and self.depth_scale <= 0:
            raise ValueError("depth_scale must be > 0 (depth PNG units per metre) or null")
        if self.depth_max <= 0 or self.rgbd_rate_hz <= 0 or self.rgbd_cloud_stride < 1:
            raise ValueError("need depth_max > 0, rgbd_rate_hz > 0 and rgbd_cloud_stride >= 1")
        return self


class PreprocessConfig(_fields_of(OdometryParams, only=("min_range", "max_range"))):
    """The range crop of every LiDAR scan (``OdometryParams.min_range``/``max_range``)."""

    deskew: Literal["imu", "constant-velocity", "none"] = "imu"  # scans with per-point times: imu (constant velocity without an IMU) | constant-velocity | none

    @model_validator(mode="after")
    def _ranges(self):
        if not 0.0 <= self.min_range < self.max_range:
            raise ValueError(f"need 0 <= min_range < max_range, got {self.min_range} and {self.max_range}")
        return self


class OdometryConfig(_fields_of(OdometryParams, exclude=("min_range", "max_range"))):
    """LiDAR scan-to-map VGICP odometry (registration/odometry.py ``OdometryParams``, less the range crop)."""

    @model_validator(mode="after")
    def _checks(self):
        if min(self.voxel_size, self.map_voxel_size, self.coarse_voxel_size) <= 0:
            raise ValueError("voxel_size, map_voxel_size and coarse_voxel_size must be > 0")
        if not self.threshold_min <= self.threshold_initial <= self.threshold_max:
            raise ValueError(
                "need threshold_min <= threshold_initial <= threshold_max, got "
                f"{self.threshold_min}, {self.threshold_initial}, {self.threshold_max}"
            )
        if self.coarse_voxel_size < self.map_voxel_size:
            raise ValueError("coarse_voxel_size must be at least map_voxel_size (the coarse pass reaches farther)")
        if not 0.0 <= self.min_fitness <= 1.0:
            raise ValueError("min_fitness is a fraction in [0, 1]")
        return self


class EkfConfig(_fields_of(EkfParams, exclude=("imu_noise", "gravity_m_s2"))):
    """The EKF (fusion/ekf.py ``EkfParams``), its IMU noise and the odometry updates' R."""

    use_imu: bool = True  # false: constant-velocity model even when the data has an IMU
    accel_noise_density: Positive | None = None  # null: from the dataset's metadata, else ImuNoise's MEMS defaults
    gyro_noise_density: Positive | None = None
    accel_bias_random_walk: Positive | None = None
    gyro_bias_random_walk: Positive | None = None
    r_trans_floor: Positive = 0.002  # m, smallest standard deviation of an odometry position update (the scan-to-map error, a few mm)
    r_rot_floor_deg: Positive = 0.02  # deg, smallest standard deviation of an odometry rotation update
    r_rmse_scale: NonNegative = 1.0  # R = floor^2 + scale * rmse^2 * inv(information)
    adaptive_r: bool = False  # innovation-based (windowed covariance matching) scaling of R
    adaptive_window: Count = 30  # updates in the matching window

    @model_validator(mode="after")
    def _checks(self):
        if self.adaptive_window < 10:
            raise ValueError("adaptive_window must be at least 10 updates")
        if not 0.5 < self.nis_gate_probability < 1.0:
            raise ValueError("nis_gate_probability must be in (0.5, 1)")
        if self.r_trans_floor <= 0 or self.r_rot_floor_deg <= 0:
            raise ValueError("r_trans_floor and r_rot_floor_deg must be > 0")
        return self


class GroundConfig(_fields_of(GroundParams)):
    """The ground as a height, roll and pitch measurement of a ground vehicle (registration/ground.py ``GroundParams``)."""

    @model_validator(mode="after")
    def _checks(self):
        if not self.min_range < self.max_range:
            raise ValueError(f"need min_range < max_range, got {self.min_range} and {self.max_range}")
        return self


class VisibilityConfig(_fields_of(VisibilityParams)):
    """Removal of moving objects' trails (mapping/visibility.py ``VisibilityParams``): map points a keyframe sees through."""


class MapConfig(_Strict):
    """The exported voxel map (LiDAR)."""

    voxel_size: Positive = 0.2  # m, exported voxel point map (first point per voxel kept)
    keyframe_distance: Positive = 1.0  # m, without a back end a scan joins the map after this much travel ...
    keyframe_angle_deg: Degrees = 10.0  # ... or this much rotation since the last scan that joined it
    background: bool = True  # keyframes, loop closure and the map's views on a second thread, in order: the same results in less wall time; false: inline
    visibility: VisibilityConfig = Field(default_factory=VisibilityConfig)


class BackendConfig(_fields_of(BackendParams)):
    """The LiDAR back end (mapping/backend.py ``BackendParams``): keyframes, loop closure, gtsam graph."""

    enabled: bool = True  # keyframes, loop closure (ICP / PSO->ICP verified), gtsam pose graph
    loop_kernel: Literal["cauchy", "huber"] | None = BackendParams.loop_kernel  # cauchy | huber | null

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
    """ATE/RPE as evo computes them."""

    max_time_diff: NonNegative = 0.01  # s, TUM association (evo's default)
    rpe_delta: Count = 1  # frames


class SimLidarConfig(_Strict):
    """The simulated spinning LiDAR."""

    beams: Count = 32
    columns: Count = 1024
    fov_up_deg: Elevation = 15.0
    fov_down_deg: Elevation = -15.0
    max_range: Positive = 80.0
    range_noise_sigma: NonNegative = 0.02  # m, Gaussian
    mount_height: Positive = 1.8  # m above the ground

    @model_validator(mode="after")
    def _fov(self):
        if self.fov_down_deg >= self.fov_up_deg:
            raise ValueError("fov_down_deg must be below fov_up_deg")
        if self.beams < 1 or self.columns < 8:
            raise ValueError("need beams >= 1 and columns >= 8")
        return self


class SimImuConfig(_fields_of(ImuNoise)):
    """The simulated IMU: ``ImuNoise``'s densities (fusion/imu.py), its rate and initial biases."""

    rate_hz: Positive = 200.0
    accel_bias_initial_sigma: NonNegative = 0.05  # m/s^2
    gyro_bias_initial_sigma: NonNegative = 0.003  # rad/s


_PRIMESENSE = CameraIntrinsics.primesense()


class SimRgbdConfig(_fields_of(CameraIntrinsics)):
    """flockmap simulate --sensor rgbd: a handheld RGB-D camera (+ the IMU) in a room."""

    width: Count = _PRIMESENSE.width  # px; the intrinsics are for this size (--width/--height rescale them)
    height: Count = _PRIMESENSE.height
    fx: Positive = _PRIMESENSE.fx  # px, PrimeSense / Kinect v1 (CameraIntrinsics.primesense)
    fy: Positive = _PRIMESENSE.fy
    cx: NonNegative = _PRIMESENSE.cx
    cy: NonNegative = _PRIMESENSE.cy
    rate_hz: Positive = 30.0
    duration_s: Positive | None = None  # s; null: the whole loop, back at rest at the start (a loop closure)
    speed_m_s: Positive = 0.6  # nominal speed along the loop (the actual speed varies by about +-25%)
    depth_scale: Positive = 5000.0  # depth PNG units per metre (TUM)
    depth_min: Positive = 0.3  # m, nearer reads invalid (0)
    depth_max: Positive = 6.0  # m, farther reads invalid (0)
    depth_sigma_a: NonNegative = 0.0012  # m: axial depth noise sigma(z) = a + b (z - c)^2 (Nguyen et al. 2012, Kinect)
    depth_sigma_b: NonNegative = 0.0019  # 1/m
    depth_sigma_c: NonNegative = 0.4  # m
    edge_dropout: Fraction = 0.5  # probability that a pixel at a depth discontinuity reads invalid
    color_noise_sigma: NonNegative = 2.0  # grey levels, Gaussian per channel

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
    """flockmap simulate: seeded worlds with ground truth."""

    size: Literal[50, 100, 150] = 50  # m, world side: 50 | 100 | 150 (the paper's three map scales)
    seed: NonNegativeInt = 0
    repetitive: bool = False  # true: identical blocks and street furniture on a regular grid (place-recognition stress test)
    rate_hz: Positive = 10.0
    stationary_s: NonNegative = 1.0  # the robot stands still first (IMU alignment), then accelerates
    speed_m_s: Positive | None = None  # null: 5, 7 or 9 m/s for the 50, 100 and 150 m worlds
    motion_distortion: bool = False  # true: rolling sweeps (each column from its own time's pose) and per-point times
    dynamic: Fraction = 0.0  # about this fraction of LiDAR returns hit moving cars and pedestrians (0: none)
    laps: Count = 1  # drive the closed tour this many times without stopping (the map stays, the distance grows)
    lidar: SimLidarConfig = Field(default_factory=SimLidarConfig)
    imu: SimImuConfig = Field(default_factory=SimImuConfig)
    rgbd: SimRgbdConfig = Field(default_factory=SimRgbdConfig)

    @model_validator(mode="after")
    def _rates(self):
        if self.imu.rate_hz < 2 * self.rate_hz:
            raise ValueError("simulator.imu.rate_hz must be at least twice simulator.rate_hz")
        if self.imu.rate_hz < 2 * self.rgbd.rate_hz:
            raise ValueError("simulator.imu.rate_hz must be at least twice simulator.rgbd.rate_hz")
        if self.speed_m_s is not None and not 0.5 <= self.speed_m_s <= 15.0:
            raise ValueError("simulator.speed_m_s must be within [0.5, 15] m/s")
        return self


class VoConfig(_fields_of(VoParams, checked=True)):
    """ORB visual odometry (registration/vo_params.py ``VoParams`` documents every key)."""


class TsdfConfig(_fields_of(TsdfParams, checked=True)):
    """The TSDF (mapping/tsdf.py ``TsdfParams``, Open3D VoxelBlockGrid)."""


class RgbdBackendConfig(_fields_of(RgbdBackendParams, checked=True)):
    """The RGB-D back end (mapping/rgbd_backend.py ``RgbdBackendParams``): ORB places, PnP + ICP loops."""

    enabled: bool = True
    loop_kernel: Literal["cauchy", "huber"] | None = RgbdBackendParams.loop_kernel  # cauchy | huber | null


class RgbdFusionConfig(_Strict):
    """The visual odometry's pose as an EKF update (with an IMU)."""

    r_trans_floor: Positive = 0.002  # m, smallest standard deviation of a visual position update
    r_rot_floor_deg: Positive = 0.1  # deg
    r_scale: Positive = 1.0  # R = floor^2 + r_scale * inv(information)

    @model_validator(mode="after")
    def _checks(self):
        if min(self.r_trans_floor, self.r_rot_floor_deg, self.r_scale) <= 0:
            raise ValueError("r_trans_floor, r_rot_floor_deg and r_scale must be > 0")
        return self


class OccupancyConfig(_fields_of(OccupancyParams, checked=True)):
    """2-D occupancy grids of LiDAR maps (mapping/occupancy.py ``OccupancyParams``) and A* planning on them."""


class RgbdConfig(_Strict):
    """The RGB-D path: ORB visual odometry, EKF with the IMU, ORB loops, TSDF."""

    vo: VoConfig = Field(default_factory=VoConfig)
    fusion: RgbdFusionConfig = Field(default_factory=RgbdFusionConfig)
    backend: RgbdBackendConfig = Field(default_factory=RgbdBackendConfig)
    tsdf: TsdfConfig = Field(default_factory=TsdfConfig)


class FlockmapConfig(_Strict):
    """flockmap's whole config tree."""

    dataset: DatasetConfig = Field(default_factory=DatasetConfig)
    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig)
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    ekf: EkfConfig = Field(default_factory=EkfConfig)
    ground: GroundConfig = Field(default_factory=GroundConfig)
    map: MapConfig = Field(default_factory=MapConfig)
    backend: BackendConfig = Field(default_factory=BackendConfig)
    rgbd: RgbdConfig = Field(default_factory=RgbdConfig)
    occupancy: OccupancyConfig = Field(default_factory=OccupancyConfig)
    evaluation: EvaluationConfig = Field(default_factory=EvaluationConfig)
    simulator: SimulatorConfig = Field(default_factory=SimulatorConfig)

    @model_validator(mode="after")
    def _cross(self):
        if self.odometry.voxel_size > self.odometry.map_voxel_size:
            raise ValueError("odometry.voxel_size must not exceed odometry.map_voxel_size (a map voxel needs "
                             "several scan points for its Gaussian)")
        return self


# ---------------------------------------------------------------------------------- loading


def merge(base: dict, over: dict) -> dict:
    """``over`` merged into a copy of ``base``, key by key (nested mappings merge, the rest replaces)."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def build_config(overrides: dict[str, Any] | None = None, source: str = "<overrides>") -> FlockmapConfig:
    """The defaults with ``overrides`` over them, validated; errors name ``source`` and the key."""
    try:
        return FlockmapConfig.model_validate(overrides or {})
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            scalar = isinstance(err.get("input"), (int, float, str, bool)) or err.get("input") is None
            value = f" (got {err['input']!r})" if scalar and err["type"] != "missing" else ""
            problems.append(f"{loc}: {err['msg']}{value}")
        raise ConfigError(f"{source}: invalid config: " + "; ".join(problems)) from None


def read_yaml(path: Path, kind: str, error: type[FlockmapError]) -> tuple[Any, str]:
    """``(document, text)`` of the YAML file ``path`` (a ``kind``, e.g. "config file"); a missing
    file, bytes that are not UTF-8 or text that is not YAML is one line of ``error`` naming it."""
    if not path.is_file():
        raise error(f"{path}: {kind} not found")
    try:
        text = path.read_text(encoding="utf-8")
        return yaml.safe_load(text), text
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (byte {exc.start}); a {kind} is YAML in UTF-8") from None
    except yaml.YAMLError as exc:
        raise error(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None,
                overrides_source: str = "overrides") -> FlockmapConfig:
    """The defaults, then the YAML file at ``path`` (if any), then ``overrides`` (from CLI flags,
    named ``overrides_source`` in errors)."""
    user: dict[str, Any] = {}
    source = overrides_source if overrides else "defaults"
    if path is not None:
        path = Path(path)
        source = str(path)
        user = read_yaml(path, "config file", ConfigError)[0] or {}
        if not isinstance(user, dict):
            raise ConfigError(f"{path}: a config file must hold a mapping at the top level")
    if overrides:
        user = merge(user, overrides)
        source = f"{path} with the {overrides_source}" if path is not None else source
    return build_config(user, source)


def config_to_dict(cfg: FlockmapConfig) -> dict[str, Any]:
    return cfg.model_dump(mode="json")


def dump_config(cfg: FlockmapConfig, path: str | Path) -> Path:
    """Write the resolved config as YAML, atomically. It loads back to an equal config."""
    return atomic_write_text(Path(path), yaml.safe_dump(config_to_dict(cfg), sort_keys=False))


def start_results_folder(out_dir: str | Path, cfg: FlockmapConfig) -> Path:
    """Create a results folder (with its parents) and write the resolved config into it as
    ``config.yaml``: every results folder carries the config that made it."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out_dir / "config.yaml")
    return out_dir


# ------------------------------------------------------------------- the shipped default YAML

_FIELD_LINE = re.compile(r"^(\s+)(\w+)\s*:[^#]*?(?:#\s?(.*))?$")


def _field_comments(cls) -> dict[str, str]:
    """Each field's comment in ``cls``'s source: its trailing ``# ...`` (with continuation lines
    ``#   ...``, indented after the hash) or a ``#:`` block right above it."""
    comments: dict[str, str] = {}
    seen = set()
    for klass in reversed(cls.__mro__):
        source_class = klass.__dict__.get("__source_class__", klass)
        if source_class in seen or source_class in (object, BaseModel, _Strict) or source_class.__module__.startswith("pydantic"):
            continue
        seen.add(source_class)
        try:
            lines = inspect.getsource(source_class).splitlines()
        except (OSError, TypeError):
            continue
        above: list[str] = []
        last = None
        for line in lines[1:]:
            stripped = line.strip()
            if stripped.startswith("#:"):
                above.append(stripped[2:].strip())
                continue
            if stripped.startswith("#  ") and last is not None and not above:  # an indented continuation
                comments[last] = (comments.get(last, "") + " " + stripped.lstrip("#").strip()).strip()
                continue
            m = _FIELD_LINE.match(line)
            if m and len(m.group(1)) == 4:  # a declaration in the class body
                name, trailing = m.group(2), (m.group(3) or "").strip()
                text = " ".join(above + ([trailing] if trailing else []))
                if text:
                    comments[name] = text
                elif name not in comments:
                    comments[name] = ""
                last = name
            else:
                last = None
            above = []
    return comments


def _first_line(doc: str | None) -> str:
    return (doc or "").strip().splitlines()[0].strip() if (doc or "").strip() else ""


def _emit(model: type[BaseModel], values: dict, indent: int, out: list[str]) -> None:
    comments = _field_comments(model)
    pad = " " * indent
    for name, field in model.model_fields.items():
        value = values[name]
        sub = field.annotation if inspect.isclass(field.annotation) and issubclass(field.annotation, BaseModel) else None
        if sub is not None:
            doc = _first_line(sub.__doc__)
            out.append(f"{pad}{name}:" + (f"  # {doc}" if doc else ""))
            _emit(sub, value, indent + 2, out)
            continue
        text = yaml.safe_dump({name: value}, default_flow_style=True, width=10_000).strip()
        if text.startswith("{") and text.endswith("}"):
            text = text[1:-1]
        comment = comments.get(name, "")
        bounds = describe([m for arg in typing.get_args(field.annotation) for m in getattr(arg, "__metadata__", ())]
                          or field.metadata)
        if bounds:
            comment = f"({bounds}) {comment}".strip()
        out.append(f"{pad}{text}" + (f"  # {comment}" if comment else ""))


def defaults_yaml() -> str:
    """The text of ``assets/default.yaml``: every default of the tree, with its declaration's comment."""
    out = [
        "# flockmap defaults, generated from the code by `make defaults` (flockmap.config.defaults_yaml):",
        "# edit the declarations, not this file. A user config holds only what it changes; it is merged",
        "# over these key by key and validated (unknown keys, NaN and broken rules are errors).",
    ]
    _emit(FlockmapConfig, config_to_dict(FlockmapConfig()), 0, out)
    return "\n".join(out) + "\n"


def write_defaults(path: str | Path) -> Path:
    return atomic_write_text(Path(path), defaults_yaml())


if __name__ == "__main__":  # make defaults
    import sys

    print(write_defaults(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "assets" / "default.yaml"))
