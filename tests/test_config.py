"""One source of defaults: the shipped YAML is generated from the code, the library's parameter
dataclasses are the config's defaults, configured values are honoured or refused, never swapped."""

from __future__ import annotations

import dataclasses
import types
from importlib import resources

import pytest
import yaml

from flockmap.config import FlockmapConfig, defaults_yaml, load_config
from flockmap.errors import ConfigError
from flockmap.fusion.ekf import EkfParams
from flockmap.fusion.imu import ImuNoise
from flockmap.mapping.backend import BackendParams
from flockmap.mapping.rgbd_backend import RgbdBackendParams
from flockmap.mapping.tsdf import TsdfParams
from flockmap.mappers.common import ekf_params
from flockmap.registration.odometry import OdometryParams
from flockmap.registration.vo_params import VoParams


def test_shipped_default_yaml_is_generated_from_the_code():
    shipped = resources.files("flockmap.assets").joinpath("default.yaml").read_text()
    assert shipped == defaults_yaml(), "assets/default.yaml is stale: run `make defaults`"
    assert load_config(None) == FlockmapConfig() == FlockmapConfig.model_validate(yaml.safe_load(shipped))


@pytest.mark.parametrize("params, section", [
    (OdometryParams, lambda c: {**c.preprocess.model_dump(), **c.odometry.model_dump()}),
    (BackendParams, lambda c: c.backend.model_dump()),
    (VoParams, lambda c: c.rgbd.vo.model_dump()),
    (RgbdBackendParams, lambda c: c.rgbd.backend.model_dump()),
    (TsdfParams, lambda c: c.rgbd.tsdf.model_dump()),
    (ImuNoise, lambda c: c.simulator.imu.model_dump()),
])
def test_library_dataclasses_carry_the_shipped_defaults(params, section):
    """``VoParams()`` in a unit test is the shipped default, because the config's default is it."""
    shipped = section(load_config())
    for f in dataclasses.fields(params):
        assert shipped[f.name] == getattr(params(), f.name), f.name


def test_ekf_defaults_have_one_home():
    cfg = load_config()
    assert ekf_params(cfg) == EkfParams()  # the packaged defaults and the library's are one


def test_a_configured_noise_density_is_used_or_refused_never_swapped():
    """``value or default`` replaced a configured 0 with the default; now 0 is refused, null means
    the data's own densities, and any positive value is used as it is."""
    cfg = load_config(overrides={"ekf": {"accel_bias_random_walk": None}})
    with pytest.raises(ConfigError, match=r"ekf.gyro_noise_density: Input should be greater than 0 \(got 0.0\)"):
        load_config(overrides={"ekf": {"gyro_noise_density": 0.0}})
    noise = ImuNoise(1e-3, 1e-4, 1e-5, 1e-6)
    assert ekf_params(cfg, noise).imu_noise == noise  # null: the data's own densities
    assert ekf_params(load_config(overrides={"ekf": {"accel_noise_density": 0.5}}), noise).imu_noise.accel_noise_density == 0.5


@pytest.mark.parametrize("text, key", [
    ("odometry:\n  voxel_size: .nan\n", "odometry.voxel_size"),
    ("ekf:\n  q_scale: .inf\n", "ekf.q_scale"),
    ("dataset:\n  rgbd_rate_hz: .nan\n", "dataset.rgbd_rate_hz"),
])
def test_nan_and_infinity_are_refused_with_the_key(tmp_path, text, key):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=rf"{path}: invalid config: {key}: .*finite"):
        load_config(path)


def test_a_partial_user_config_keeps_every_other_default(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("rgbd:\n  vo:\n    nfeatures: 500\n")
    cfg = load_config(path)
    assert cfg.rgbd.vo.nfeatures == 500 and cfg.rgbd.vo.fast_threshold == VoParams().fast_threshold
    assert cfg.model_dump(exclude={"rgbd"}) == FlockmapConfig().model_dump(exclude={"rgbd"})


@pytest.mark.parametrize("overrides, message", [
    ({"dataset": {"default_rate_hz": 0}}, r"dataset.default_rate_hz: Input should be greater than 0 \(got 0\)"),
    ({"map": {"voxel_size": 0}}, r"map.voxel_size: Input should be greater than 0 \(got 0\)"),
    ({"map": {"voxel_size": -0.2}}, r"map.voxel_size: Input should be greater than 0 \(got -0.2\)"),
    ({"ekf": {"q_scale": -5.0}}, r"ekf.q_scale: Input should be greater than 0 \(got -5.0\)"),
    ({"odometry": {"covariance_neighbours": 0}}, r"odometry.covariance_neighbours: Input should be greater than or equal to 1 \(got 0\)"),
    ({"dataset": {"imu_gap_factor": -1}}, r"dataset.imu_gap_factor: Input should be greater than 1 \(got -1\)"),
    ({"evaluation": {"rpe_delta": 0}}, r"evaluation.rpe_delta: Input should be greater than or equal to 1 \(got 0\)"),
    ({"evaluation": {"max_time_diff": -0.01}}, r"evaluation.max_time_diff: Input should be greater than or equal to 0"),
    ({"backend": {"loop_sc_ratio": 1.5}}, r"backend.loop_sc_ratio: Input should be less than or equal to 1 \(got 1.5\)"),
    ({"rgbd": {"vo": {"grid": [0, 2]}}}, r"rgbd.vo.grid.0: Input should be greater than or equal to 1 \(got 0\)"),
    ({"rgbd": {"tsdf": {"jpeg_quality": 101}}}, r"rgbd.tsdf.jpeg_quality: Input should be less than or equal to 100"),
])
def test_every_numeric_setting_has_a_declared_range(overrides, message):
    """Checked at load time: the error names the key, the value and the allowed range."""
    with pytest.raises(ConfigError, match=message):
        load_config(overrides=overrides)


def _unbounded_numeric_fields(model, prefix=""):
    import inspect
    import typing

    from pydantic import BaseModel

    def parts(a):  # Optional / Union members, each without its Annotated wrapper, with its bounds
        for x in typing.get_args(a) if typing.get_origin(a) in (typing.Union, types.UnionType) else (a,):
            if typing.get_origin(x) is typing.Annotated:
                yield typing.get_args(x)[0], True
            else:
                yield x, False

    out = []
    for name, f in model.model_fields.items():
        a = f.annotation
        if inspect.isclass(a) and issubclass(a, BaseModel):
            out += _unbounded_numeric_fields(a, f"{prefix}{name}.")
            continue
        for base, bounded in parts(a):
            if typing.get_origin(base) is tuple:  # every element bounded
                bounded = all(typing.get_origin(e) is typing.Annotated for e in typing.get_args(base) if e is not Ellipsis)
                base = int
            if base in (int, float) and not (bounded or f.metadata):
                out.append(prefix + name)
    return out


def test_every_numeric_field_declares_its_range():
    """A new numeric setting without a range fails here (booleans, strings and Literals aside)."""
    from pydantic import BaseModel

    assert _unbounded_numeric_fields(FlockmapConfig) == []

    class Careless(BaseModel):  # the check itself can fail
        speed: float = 1.0
        limit: float | None = None
        grid: tuple[int, int] = (1, 1)

    assert _unbounded_numeric_fields(Careless) == ["speed", "limit", "grid"]
