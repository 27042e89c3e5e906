"""Visibility-based removal of moving objects from the map (the Removert / ERASOR / Dynablox family).

A map point that some keyframe's scan *sees through* was not there when that scan was taken: a
ray of the scan passed the point's position and hit something farther away. Moving cars and
pedestrians leave trails of such points; static surfaces never do (a ray cannot pass through a
wall). So, for each keyframe:

1. its full-resolution scan becomes a spherical range image (``azimuth_res_deg`` x
   ``elevation_res_deg`` pixels, the nearest return per pixel), kept as float16 with the keyframe;
2. the image is eroded with a ``window`` x ``window`` minimum filter, so a pixel reads the nearest
   return of its neighbourhood: a static point between two beams, at a surface's edge, on a thin
   pole or on the ground at grazing incidence always has a neighbour at or in front of it;
3. every map point within ``max_range`` of the keyframe is projected into the image (at the
   keyframe's current graph pose); it is seen through, and removed, when the eroded range of its
   pixel exceeds its own range by more than ``margin_m + margin_frac * range``. Pixels without
   any return in the neighbourhood (sky, dropouts) say nothing; points outside the image's
   elevation span are kept.

Every keyframe judges every map point near it, before and after it in time, so a parked car that
drives off is removed by the later scans and a car that parks later by the earlier ones; what
stays is what no scan ever saw through. Each view is one compiled pass over the points near it
(:mod:`flockmap.mapping.range_kernels`).

The range test is blind right above the ground: the eroded image holds the ground's nearer
return from the row below, so the lowest part of a car or a pedestrian that has gone survives.
A second, ERASOR-style test covers that layer (``ground_test``): the keyframe's returns are
binned on a horizontal polar grid in its sensor frame (``bin_range_m`` x ``bin_azimuth_deg``);
a bin whose returns span at most ``flat_height_m`` in height saw bare ground (unless one of its
eight neighbours holds something standing: a wall's foot seen at grazing incidence, an object
across the bin edge), and map points in it that stand more than ``ground_margin_m`` above its
highest return and less than
``low_height_m`` above its lowest are removed. It assumes a sensor mounted level (its z axis
along gravity, as on a car): the bins are in the sensor frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated

from annotated_types import MinLen

import numpy as np
from scipy.ndimage import maximum_filter

from flockmap.mapping import range_kernels
from flockmap.registration.deskew import Sweep
from flockmap.ranges import Count, NonNegative, Positive, PositiveFraction


@dataclass(frozen=True)
class VisibilityParams:
    enabled: bool = True  # remove map points that a keyframe's scan sees through (moving objects' trails)
    odometry_filter: bool = True  # register and map only the scan points in space that no scan lags_s earlier saw free (after an IMU prediction only)
    lags_s: Annotated[tuple[Positive, ...], MinLen(1)] = (0.2, 0.5, 1.0, 2.0)  # s, the ages of the earlier scans odometry_filter asks
    odometry_map_delay_s: NonNegative = 0.5  # s, the odometry's local map takes each scan this late, without what the scans lags_s before and up to this after it saw through; 0: at once
    odometry_map_delay_min_scans: Count = 2  # ... only when at least this many scans come within the delay (the first five intervals' median period); a 2 Hz sensor's scans go in at once
    scan_window_s: NonNegative = 5.0  # s, a keyframe's points join the map only once every scan this close to it in time (before and after) has judged them, without those one saw through; 0: at once, judged by the keyframes' views only
    movers_gate: bool = True  # the per-scan tests above (and the keyframes' views) run only while a probe sees movers (mapping/moving_points.py MoverGate); false: always
    movers_probe_s: Positive = 0.5  # s, how often the probe tests the scan's registered points, against the scan this much older
    movers_threshold: PositiveFraction = 0.005  # the fraction of them that scan must have seen through to open the gate ...
    movers_hold_s: Positive = 10.0  # s, ... which stays open this long after the probe (what waited while it was open is judged either way)
    movers_lone_hold_s: Positive = 2.0  # s, ... but only this long after a probe that followed a quiet one (a static world's rare spike; at most movers_hold_s)
    azimuth_res_deg: Positive = 0.5  # deg, range image columns
    elevation_res_deg: Positive = 1.0  # deg, range image rows
    window: Count = 3  # pixels, the minimum filter's width (odd): the nearest return of the neighbourhood
    margin_m: NonNegative = 0.1  # m, a point must lie this far in front of the measured range ...
    margin_frac: NonNegative = 0.0025  # ... plus this fraction of its range
    min_range: NonNegative = 1.0  # m, nearer map points are not judged (the vehicle)
    max_range: Positive = 40.0  # m, farther map points are not judged (a pixel spans too much there)
    ground_test: bool = True  # also remove low points standing on ground that a keyframe saw bare (ERASOR-style bins)
    bin_range_m: Positive = 1.0  # m, radial size of the ground test's polar bins (sensor frame, horizontal)
    bin_azimuth_deg: Positive = 2.0  # deg, angular size of the bins
    bin_min_points: Count = 3  # returns a bin needs before it says anything
    flat_height_m: Positive = 0.15  # m, a bin whose returns span at most this height saw bare ground
    ground_margin_m: NonNegative = 0.1  # m, map points this far above such a bin's highest return are removed ...
    low_height_m: Positive = 0.6  # m, ... up to this height above its lowest (higher ones: the range test's job)


@dataclass(frozen=True)
class RangeImage:
    """The nearest return per (elevation, azimuth) pixel of one scan, eroded; inf: no return near."""

    ranges: np.ndarray  # (rows, cols) float16 (float32 once widened), metres
    el0: float  # rad, elevation of the lower edge of row 0
    az_res: float  # rad
    el_res: float  # rad
    ground: np.ndarray | None = None  # (2, rings, sectors) float16 lowest / highest z per bare-ground bin, nan: no say
    origins: np.ndarray | None = None  # (cols, 3) float32: where a motion-distorted sweep's sensor was per column

    @staticmethod
    def from_points(points_sensor: np.ndarray, params: VisibilityParams, sweep: Sweep | None = None) -> "RangeImage":
        """The image of a scan's points (sensor frame). A motion-distorted sweep, deskewed into this
        frame, gives its :class:`~flockmap.registration.deskew.Sweep` (each point's time, the
        sensor's origin at the knots): every ray then starts where the sensor was when it fired. Rays from the frame's origin instead pass up to a sweep's travel (1 m at
        10 m/s) beside the real ones, and static points near every occluding edge read as seen
        through (measured on the motion-distorted 100 m world below)."""
        az_res, el_res = np.radians(params.azimuth_res_deg), np.radians(params.elevation_res_deg)
        cols = int(np.ceil(2.0 * np.pi / az_res))
        pts = np.ascontiguousarray(points_sensor, dtype=np.float64)
        if sweep is not None:
            knots = np.ascontiguousarray(sweep.origins, dtype=np.float64)
            args = (np.ascontiguousarray(sweep.point_times, dtype=np.float32), knots[:, 0].copy(), knots[:, 1:].copy())
        else:
            args = (range_kernels.NO_TIMES, range_kernels.NO_KNOTS, range_kernels.NO_ORIGINS)
        img, el0, column_origins = range_kernels.range_image(pts.astype(np.float32), az_res, el_res, cols,
                                                             int(params.window) | 1, *args)
        if len(img) == 0:
            return RangeImage(np.full((1, cols), np.inf, dtype=np.float16), 0.0, az_res, el_res)
        ground = None
        if params.ground_test:
            ground = _ground_bins(pts, params)
        return RangeImage(img.astype(np.float16), float(el0), az_res, el_res, ground,
                          None if sweep is None else column_origins)

    def seen_through(self, points_sensor: np.ndarray, params: VisibilityParams) -> np.ndarray:
        """(N,) bool: the scan saw past each point (sensor-frame points)."""
        return seen_through_mask(points_sensor, [(np.eye(4), self)], params)

    def widened(self) -> "RangeImage":
        """The same image in float32 (exact: every float16 is a float32), for an image asked many
        times (the recent views): the test reads float32, and the conversion is then made once."""
        ground = None if self.ground is None else self.ground.astype(np.float32)
        return dataclasses.replace(self, ranges=self.ranges.astype(np.float32), ground=ground)

    def mark(self, xs, ys, zs, candidates: np.ndarray, removed: np.ndarray, T_world_sensor: np.ndarray,
             params: VisibilityParams) -> None:
        """Set ``removed`` at the ``candidates`` (indices into the world coordinates ``xs``, ``ys``,
        ``zs``) that this image, taken at ``T_world_sensor``, saw through (:mod:`flockmap.mapping.range_kernels`)."""
        ground = _NO_GROUND if self.ground is None else self.ground.astype(np.float32, copy=False)
        origins = range_kernels.NO_COLUMN_ORIGINS if self.origins is None else self.origins
        range_kernels.mark_seen_through(
            xs, ys, zs, candidates, removed, np.ascontiguousarray(T_world_sensor[:3, 3], dtype=np.float32),
            np.ascontiguousarray(T_world_sensor[:3, :3].T, dtype=np.float32), self.ranges.astype(np.float32, copy=False),
            self.el0, self.az_res, self.el_res, params.min_range, params.max_range, params.margin_m,
            params.margin_frac, ground, params.bin_range_m, np.radians(params.bin_azimuth_deg),
            params.ground_margin_m, params.low_height_m, origins)


_NO_GROUND = np.zeros((2, 0, 0), dtype=np.float32)


def _grid_shape(params: VisibilityParams) -> tuple[int, int]:
    return int(np.ceil(params.max_range / params.bin_range_m)), int(np.ceil(360.0 / params.bin_azimuth_deg))


def _ground_bins(points_sensor: np.ndarray, params: VisibilityParams) -> np.ndarray:
    """ERASOR's region-wise height test, reduced to what the range image cannot do: per polar bin
    the lowest and highest z of the scan's returns, kept (else nan) only where they span at most
    ``flat_height_m``: there the scan saw bare ground and nothing standing on it."""
    rings, sectors = _grid_shape(params)
    p = np.ascontiguousarray(points_sensor, dtype=np.float64)
    lo, hi, count = range_kernels.bin_extremes(p, float(params.bin_range_m), float(np.radians(params.bin_azimuth_deg)),
                                               float(params.min_range), rings, sectors)
    bare = (count >= params.bin_min_points) & (hi - lo <= params.flat_height_m)
    # a bin next to one with something standing in it says nothing (a wall's foot seen at grazing
    # incidence, an object straddling the bin edge): like the range image's erosion
    standing = ((count > 0) & ~bare).reshape(rings, sectors)
    near_standing = maximum_filter(standing, size=(3, 3), mode=("constant", "wrap"), cval=False).reshape(-1)
    bare &= ~near_standing
    out = np.full((2, rings * sectors), np.nan)
    out[0, bare], out[1, bare] = lo[bare], hi[bare]
    return out.reshape(2, rings, sectors).astype(np.float16)


_DIRECT_POINTS = 50_000  # at most this many points: no grid (measured: 3283 points, 4 views, 2.1 -> 1.2 ms)


class _PointCells:
    """The points bucketed on a cubic grid of ``cell`` metres, stored cell by cell (:attr:`points`,
    :attr:`order` their original indices): the points of the cells a ball touches, so that a
    keyframe judges only the map near it (the whole map's distance test per keyframe grew with the
    map and made the final removal quadratic in the run)."""

    def __init__(self, points: np.ndarray, cell: float):
        self.cell = cell
        ijk = np.floor(points / cell).astype(np.int64)
        self.lo = ijk.min(axis=0)
        self.shape = ijk.max(axis=0) - self.lo + 1
        flat = np.ravel_multi_index((ijk - self.lo).T, self.shape)
        self.order = np.argsort(flat, kind="stable")
        self.points = points[self.order]
        self.keys, self.starts = np.unique(flat[self.order], return_index=True)
        self.ends = np.append(self.starts[1:], len(flat))

    def near(self, center: np.ndarray, radius: float) -> np.ndarray:
        """Indices into :attr:`points` of those in the cells overlapping the ball (a superset of it)."""
        a = np.maximum(np.floor((center - radius) / self.cell).astype(np.int64) - self.lo, 0)
        b = np.minimum(np.floor((center + radius) / self.cell).astype(np.int64) - self.lo, self.shape - 1)
        if (b < a).any():
            return np.zeros(0, dtype=np.int64)
        grid = np.stack(np.meshgrid(*[np.arange(a[d], b[d] + 1) for d in range(3)], indexing="ij"), -1).reshape(-1, 3)
        flat = np.ravel_multi_index(grid.T, self.shape)
        pos = np.searchsorted(self.keys, flat)
        hit = pos < len(self.keys)
        hit[hit] = self.keys[pos[hit]] == flat[hit]
        pos = pos[hit]
        if len(pos) == 0:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate([np.arange(s, e) for s, e in zip(self.starts[pos], self.ends[pos])])


def seen_through_mask(points_world: np.ndarray, views: list[tuple[np.ndarray, RangeImage]],
                      params: VisibilityParams, num_threads: int = 1) -> np.ndarray:
    """(N,) bool: the world points that at least one view ``(T_world_sensor, RangeImage)`` saw through.

    Each view tests only the points in the grid cells within ``max_range`` of it (then the exact
    distance), so the cost is the views times the points near each, not times the whole map.
    ``num_threads`` > 1 judges views in parallel (the compiled test releases the GIL); the
    result is the union over the views either way, so it does not depend on the order."""
    pts = np.asarray(points_world, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    # a few points (one scan, in the odometry's filter) are judged by every view directly: the
    # grid's bucketing and lookups cost more than the distance test it saves
    cells = _PointCells(pts, 0.5 * params.max_range) if len(pts) > _DIRECT_POINTS else None
    ordered = pts if cells is None else cells.points
    every = np.arange(len(pts)) if cells is None else None
    removed = np.zeros(len(pts), dtype=bool)  # in cell order until the end
    # float32 columns: the gathers over the points near each view move half the bytes (the
    # offsets from a view are at most max_range: 4 um rounding)
    xs, ys, zs = (np.ascontiguousarray(ordered[:, i], dtype=np.float32) for i in range(3))

    def judge(view) -> None:
        T_world_sensor, image = view
        cand = every if cells is None else cells.near(T_world_sensor[:3, 3], params.max_range)
        image.mark(xs, ys, zs, cand, removed, T_world_sensor, params)  # a point already removed is skipped

    if num_threads > 1 and len(views) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(num_threads) as pool:
            list(pool.map(judge, views))
    else:
        for view in views:
            judge(view)
    if cells is None:
        return removed
    out = np.zeros(len(pts), dtype=bool)
    out[cells.order] = removed
    return out
