"""The sweep file: which datasets, systems and configs; validated whole before any work.

```yaml
datasets:
  - simulate: {size: 50, seed: 1, frames: 60}   # generated on the worker, cached by its options
  - path: ../shared/data/kitti_odometry_00_scans_1-10   # relative to this file
    format: kitti
    frames: 10                                  # optional: the first 10 frames only
systems: [flockmap, kiss-icp]                   # any system `compare` knows
configs:                                        # overrides over the defaults; flockmap only
  default: {}
  no_imu: {ekf: {use_imu: false}}
seeds: [0, 1, 2]        # optional: each `simulate:` dataset without a seed, once per seed
frames: null            # optional: a frame cap for every dataset without its own
snapshot: false         # optional: render snapshot.png in each flockmap task's folder
```

A ``simulate:`` mapping holds ``simulator`` config keys (``size``, ``seed``, ``repetitive``,
``speed_m_s``, ``lidar: {...}``, ``rgbd: {...}``, ...) plus ``sensor: lidar|rgbd`` and ``frames``.
Every error is one line naming the file and the key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, ValidationError, model_validator

from flockmap.config import build_config, merge, read_yaml
from flockmap.datasets.registry import FORMATS
from flockmap.errors import ConfigError
from flockmap.ranges import Count, NonNegativeInt

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


class SweepError(ConfigError):
    """A sweep file is unreadable, has unknown keys or names something that does not exist."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class _DatasetEntry(_Strict):
    simulate: dict[str, Any] | None = None
    path: str | None = None
    format: Literal["auto", *FORMATS] | None = None  # type: ignore[valid-type]
    frames: Count | None = None
    name: str | None = None

    @model_validator(mode="after")
    def _one_source(self):
        if (self.simulate is None) == (self.path is None):
            raise ValueError("give exactly one of simulate: {...} or path: FOLDER")
        if self.simulate is not None and self.format is not None:
            raise ValueError("format: applies to path: datasets (a simulation knows its own)")
        if self.name is not None and not _NAME.match(self.name):
            raise ValueError(f"name {self.name!r}: letters, digits and _ . + - only")
        return self


class _SweepFile(_Strict):
    datasets: list[_DatasetEntry]
    systems: list[str] = ["flockmap"]
    configs: dict[str, dict[str, Any] | None] = {"default": {}}
    seeds: list[NonNegativeInt] | None = None
    frames: Count | None = None
    snapshot: bool = False

    @model_validator(mode="after")
    def _checks(self):
        if not self.datasets:
            raise ValueError("datasets: list at least one")
        if not self.systems:
            raise ValueError("systems: list at least one")
        if not self.configs:
            raise ValueError("configs: name at least one (default: {} is the defaults)")
        if self.seeds is not None and (not self.seeds or len(set(self.seeds)) != len(self.seeds)):
            raise ValueError("seeds: a non-empty list without repeats")
        return self


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset of the sweep, normalised: what its content key is made of."""

    name: str
    spec: dict  # {"simulate": {"sensor", "frames", "simulator": {...resolved}}} or {"path", "format", "frames"}
    seed: int | None  # the simulation's seed; None for recorded data

    @property
    def frames(self) -> int | None:
        return self.spec.get("frames") if "path" in self.spec else None

    @property
    def format(self) -> str | None:
        return self.spec.get("format")


@dataclass(frozen=True)
class Sweep:
    source: str  # the sweep file, for messages
    datasets: tuple[DatasetSpec, ...]
    systems: tuple[str, ...]
    configs: dict[str, dict] = field(default_factory=dict)  # name -> overrides (flockmap)
    snapshot: bool = False
    text: str = ""  # the file as read


def _build(overrides: dict, source: str):
    try:
        return build_config(overrides, source)
    except ConfigError as exc:
        raise SweepError(str(exc)) from None


def known_systems() -> tuple[str, ...]:
    """Every system the sweep can run: flockmap and each baseline ``compare`` knows."""
    from flockmap.baselines.registry import baseline_names

    return ("flockmap", *baseline_names())


def _problems(exc: ValidationError) -> str:
    out = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        scalar = isinstance(err.get("input"), (int, float, str, bool)) or err.get("input") is None
        value = f" (got {err['input']!r})" if scalar and err["type"] != "missing" else ""
        msg = err["msg"].removeprefix("Value error, ")
        out.append(f"{loc}: {msg}{value}" if loc else msg)  # a whole-file rule names its keys itself
    return "; ".join(out)


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file; a problem is a :class:`SweepError` naming the file and key."""
    path = Path(path)
    raw, text = read_yaml(path, "sweep file", SweepError)
    if not isinstance(raw, dict):
        raise SweepError(f"{path}: a sweep file holds a mapping with datasets:, systems: and configs:")
    try:
        doc = _SweepFile.model_validate(raw)
    except ValidationError as exc:
        raise SweepError(f"{path}: {_problems(exc)}") from None
    systems = known_systems()
    for i, s in enumerate(doc.systems):
        if s not in systems:
            raise SweepError(f"{path}: systems.{i}: unknown system {s!r}; choose from {', '.join(systems)}")
    if len(set(doc.systems)) != len(doc.systems):
        raise SweepError(f"{path}: systems: lists a system twice")
    configs: dict[str, dict] = {}
    for name, over in doc.configs.items():
        if not _NAME.match(str(name)):
            raise SweepError(f"{path}: configs.{name}: a config name is letters, digits and _ . + - only")
        if not isinstance(over or {}, dict):
            raise SweepError(f"{path}: configs.{name}: a mapping of config overrides")
        _build(over or {}, f"{path}: configs.{name}")  # fails here, before any work
        configs[str(name)] = over or {}
    datasets: list[DatasetSpec] = []
    for i, entry in enumerate(doc.datasets):
        datasets += _datasets_of(entry, i, doc, path)
    names = [d.name for d in datasets]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SweepError(f"{path}: datasets: the name(s) {', '.join(dup)} are used twice; give each a name:")
    return Sweep(str(path), tuple(datasets), tuple(doc.systems), configs, doc.snapshot, text)


def _datasets_of(entry: _DatasetEntry, i: int, doc: _SweepFile, path: Path) -> list[DatasetSpec]:
    where = f"{path}: datasets.{i}"
    frames = entry.frames if entry.frames is not None else doc.frames
    if entry.path is not None:
        folder = Path(entry.path).expanduser()
        if not folder.is_absolute():
            folder = (path.parent / folder).resolve()
        if not folder.exists():
            raise SweepError(f"{where}.path: {folder} does not exist (paths are relative to the sweep file)")
        fmt = entry.format or "auto"
        return [DatasetSpec(entry.name or folder.name, {"path": str(folder), "format": fmt, "frames": frames}, None)]
    opts = dict(entry.simulate)
    sensor = opts.pop("sensor", "lidar")
    if sensor not in ("lidar", "rgbd"):
        raise SweepError(f"{where}.simulate.sensor: lidar or rgbd (got {sensor!r})")
    sim_frames = opts.pop("frames", frames)
    if sim_frames is not None and (isinstance(sim_frames, bool) or not isinstance(sim_frames, int) or sim_frames < 1):
        raise SweepError(f"{where}.simulate.frames: a whole number >= 1 (got {sim_frames!r})")
    seeds = [opts["seed"]] if "seed" in opts else (doc.seeds or [_build({}, "defaults").simulator.seed])
    out = []
    for seed in seeds:
        sim = _build({"simulator": merge(opts, {"seed": seed})}, f"{where}.simulate").simulator
        resolved = sim.model_dump(mode="json")
        if sensor == "lidar":
            auto = f"sim{sim.size}{'-rep' if sim.repetitive else ''}-s{sim.seed}"
        else:
            auto = f"room-s{sim.seed}"
        name = entry.name if entry.name is not None and len(seeds) == 1 else \
            f"{entry.name}-s{sim.seed}" if entry.name is not None else auto
        out.append(DatasetSpec(name, {"simulate": {"sensor": sensor, "frames": sim_frames, "simulator": resolved}},
                               sim.seed))
    return out
