"""``sensor_msgs/PointCloud2`` to arrays and back, vectorised with numpy structured dtypes.

A PointCloud2 is ``height x width`` points of ``point_step`` bytes each (rows ``row_step`` bytes
apart, possibly padded), laid out by its ``fields`` (name, byte offset, datatype, count) in the
byte order ``is_bigendian`` says. :func:`decode` turns one into ``(points, intensity,
point_times)``: (N, 3) float64 metres with every point holding a NaN or inf coordinate dropped
(unordered and organised clouds alike), (N,) float32 intensity when there is an ``intensity``
field, and (N,) float64 seconds of each return from the message's ``header.stamp`` when the
cloud records per-point times, in the convention of the driver that wrote it:

=================  ===========  ==============================================  ================
field              driver       meaning                                         to seconds
=================  ===========  ==============================================  ================
``t``              Ouster       uint32 ns from the scan's start (= the stamp)   ``t * 1e-9``
``time``           Velodyne     float32 s relative to the stamp                 ``time``
``timestamp``      Hesai        float64 absolute s (the stamp's clock)          ``ts - stamp``
``offset_time``    Livox        uint32 ns from the stamp                        ``ot * 1e-9``
=================  ===========  ==============================================  ================

The first field of that list that is present wins. :func:`encode` writes the same layouts (the
simulator's data made into bags, and the tests' oracle for each convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockmap.errors import DatasetError

#: sensor_msgs/PointField datatypes -> numpy kind (little-endian form; the byte order is per message)
DATATYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_DATATYPE_OF = {v: k for k, v in DATATYPES.items()}

#: per-point time conventions, in the order they are looked for: field -> (dtype written, driver)
TIME_FIELDS: dict[str, tuple[str, str]] = {
    "t": ("u4", "Ouster: uint32 ns from the scan start"),
    "time": ("f4", "Velodyne: float32 s relative to the stamp"),
    "timestamp": ("f8", "Hesai: float64 absolute s"),
    "offset_time": ("u4", "Livox: uint32 ns from the stamp"),
}


@dataclass(frozen=True)
class DecodedCloud:
    points: np.ndarray  # (N, 3) float64, finite
    intensity: np.ndarray | None  # (N,) float32
    point_times: np.ndarray | None  # (N,) float64 s from the stamp
    time_field: str | None  # which convention gave point_times


def stamp_seconds(stamp) -> float:
    """A ``builtin_interfaces/Time`` (ROS1 ``time``) as float seconds."""
    return int(stamp.sec) + int(stamp.nanosec) * 1e-9


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def point_dtype(fields, point_step: int, bigendian: bool, where: str) -> np.dtype:
    """The structured dtype of one point from a message's ``fields``; raises naming ``where``."""
    order = ">" if bigendian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        kind = DATATYPES.get(int(f.datatype))
        if kind is None:
            raise DatasetError(f"{where}: PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        count = max(int(f.count), 1)
        size = np.dtype(kind).itemsize * count
        if f.offset < 0 or f.offset + size > point_step:
            raise DatasetError(f"{where}: PointCloud2 field {f.name!r} (offset {f.offset}, {size} bytes) "
                               f"does not fit the point_step of {point_step} bytes")
        if f.name in names or not f.name:  # duplicate or nameless padding fields: skip
            continue
        names.append(f.name)
        formats.append(order + kind if count == 1 else (order + kind, (count,)))
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def structured_points(msg, where: str) -> np.ndarray:
    """The (height * width,) structured array of a PointCloud2 message (a view of its data)."""
    height, width, step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    if step <= 0:
        raise DatasetError(f"{where}: PointCloud2 point_step is {step}")
    dtype = point_dtype(msg.fields, step, bool(msg.is_bigendian), where)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    row_step = row_step if row_step >= width * step else width * step
    if height * width == 0:
        return np.zeros(0, dtype=dtype)
    need = (height - 1) * row_step + width * step
    if data.size < need:
        raise DatasetError(f"{where}: PointCloud2 holds {data.size} bytes, {height}x{width} points of "
                           f"{step} bytes (rows {row_step} bytes apart) need {need}")
    if row_step == width * step:
        return np.frombuffer(data[: height * row_step].tobytes() if not data.flags.c_contiguous else data,
                             dtype=dtype, count=height * width)
    rows = np.lib.stride_tricks.as_strided(data, shape=(height, width * step), strides=(row_step, 1))
    return np.ascontiguousarray(rows).view(dtype).reshape(-1)


def decode(msg, where: str) -> DecodedCloud:
    """Points, intensity and per-point times of one PointCloud2 message (see the module doc)."""
    arr = structured_points(msg, where)
    names = arr.dtype.names or ()
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise DatasetError(f"{where}: PointCloud2 has no {'/'.join(missing)} field (fields: {', '.join(names)})")
    multi = [c for c in "xyz" if arr[c].ndim != 1]
    if multi:
        raise DatasetError(f"{where}: PointCloud2 field {multi[0]!r} has count {arr[multi[0]].shape[1]}, expected 1")
    xyz = np.stack([arr[c].astype(np.float64) for c in "xyz"], axis=1)
    ok = np.isfinite(xyz).all(axis=1)
    if not ok.all():
        xyz = xyz[ok]
    intensity = arr["intensity"][ok].astype(np.float32) if "intensity" in names else None
    if intensity is not None and intensity.ndim != 1:
        intensity = None
    field = next((f for f in TIME_FIELDS if f in names and arr[f].ndim == 1), None)
    times = None
    if field is not None:
        raw = arr[field][ok]
        if field in ("t", "offset_time"):
            times = raw.astype(np.float64) * 1e-9
        elif field == "time":
            times = raw.astype(np.float64)
        else:
            times = raw.astype(np.float64) - stamp_seconds(msg.header.stamp)
        if not np.isfinite(times).all():
            raise DatasetError(f"{where}: non-finite per-point times in field {field!r}")
    return DecodedCloud(xyz, intensity, times, field)


def encode_fields(points: np.ndarray, intensity: np.ndarray | None, point_times: np.ndarray | None,
                  stamp_s: float, time_field: str | None) -> tuple[list[tuple[str, int, int, int]], int, bytes]:
    """``(fields as (name, offset, datatype, count), point_step, data)`` of a little-endian cloud.

    ``x, y, z`` float32, then ``intensity`` float32, then the time field in ``time_field``'s
    convention (:data:`TIME_FIELDS`) made from ``point_times`` (seconds from the stamp
    ``stamp_s``). The unsigned conventions (``t``, ``offset_time``) cannot hold a time before the
    stamp: a negative ``point_times`` raises ValueError.
    """
    points = np.asarray(points, dtype=np.float64)
    cols = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if intensity is not None:
        cols.append(("intensity", "<f4"))
    if time_field is not None:
        if point_times is None:
            raise ValueError(f"time field {time_field!r} needs point_times")
        if time_field not in TIME_FIELDS:
            raise ValueError(f"unknown time field {time_field!r} (known: {', '.join(TIME_FIELDS)})")
        cols.append((time_field, "<" + TIME_FIELDS[time_field][0]))
    dtype = np.dtype(cols)
    arr = np.zeros(len(points), dtype=dtype)
    for i, c in enumerate("xyz"):
        arr[c] = points[:, i]
    if intensity is not None:
        arr["intensity"] = intensity
    if time_field is not None:
        pt = np.asarray(point_times, dtype=np.float64)
        if time_field in ("t", "offset_time"):
            if (pt < 0).any():
                raise ValueError(f"time field {time_field!r} is unsigned: point times before the stamp cannot be written")
            arr[time_field] = np.round(pt * 1e9).astype(np.uint32)
        elif time_field == "time":
            arr[time_field] = pt
        else:
            arr[time_field] = pt + stamp_s
    fields = [(name, dtype.fields[name][1], _DATATYPE_OF[dtype.fields[name][0].str[1:]], 1) for name in dtype.names]
    return fields, dtype.itemsize, arr.tobytes()
