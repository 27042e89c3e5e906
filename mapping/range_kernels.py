"""The range image's per-point loops, compiled (numba): building an image, and the seen-through test.

:mod:`flockmap.mapping.visibility` says what they compute; this module only runs it. In numpy the
same work took several array passes per scan (trigonometry, a sort of pixel keys, gathers) and was
a third of a LiDAR frame's time: on the 100 m world (28k returns a scan, 3.2k registered points,
ten views asked per frame) the range image of a scan took 2.1 ms and the moving-point tests 4.2 ms
a frame. One compiled pass per scan and per view does each point once, in float64.

The functions are compiled on first use and cached beside this file (``cache=True``); they release
the GIL, so the map's final removal judges views on several threads.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_TWO_PI = 2.0 * math.pi


@njit(cache=True, nogil=True)
def _azimuth(x: float, y: float) -> float:
    a = math.atan2(y, x)
    return a + _TWO_PI if a < 0.0 else a


@njit(cache=True, nogil=True)
def range_image(points: np.ndarray, az_res: float, el_res: float, cols: int, window: int):
    """(image, el0) of sensor-frame ``points`` (N, 3): the nearest return per (elevation row,
    azimuth column) pixel, row 0 starting at the lowest return's elevation ``el0``, then eroded
    with a ``window`` x ``window`` minimum filter (wrapping in azimuth, nothing beyond the first and
    last rows); inf where no return is near. ``(empty (0, cols), 0.0)`` when no point has a range."""
    n = points.shape[0]
    r = np.empty(n)
    az = np.empty(n)
    el = np.empty(n)
    el_lo, el_hi, m = np.inf, -np.inf, 0
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        ri = math.sqrt(x * x + y * y + z * z)
        if not ri > 0.0:
            continue
        e = math.asin(min(1.0, max(-1.0, z / ri)))
        r[m], az[m], el[m] = ri, _azimuth(x, y), e
        el_lo, el_hi = min(el_lo, e), max(el_hi, e)
        m += 1
    if m == 0:
        return np.full((0, cols), np.inf), 0.0
    rows = int(math.floor((el_hi - el_lo) / el_res)) + 1
    img = np.full((rows, cols), np.inf)
    for i in range(m):
        row = min(rows - 1, max(0, int(math.floor((el[i] - el_lo) / el_res))))
        col = int(math.floor(az[i] / az_res)) % cols
        if r[i] < img[row, col]:
            img[row, col] = r[i]
    half = window // 2
    if half > 0:
        img = _erode(img, half)
    return img, el_lo


@njit(cache=True, nogil=True)
def _erode(img: np.ndarray, half: int) -> np.ndarray:
    """Minimum over the (2 half + 1)^2 neighbourhood: columns wrap, rows stop at the edges."""
    rows, cols = img.shape
    across = np.empty_like(img)
    for i in range(rows):
        for j in range(cols):
            v = img[i, j]
            for d in range(1, half + 1):
                v = min(v, img[i, (j + d) % cols], img[i, (j - d) % cols])
            across[i, j] = v
    out = np.empty_like(img)
    for i in range(rows):
        for j in range(cols):
            v = across[i, j]
            for k in range(max(0, i - half), min(rows, i + half + 1)):
                v = min(v, across[k, j])
            out[i, j] = v
    return out


@njit(cache=True, nogil=True)
def mark_seen_through(xs, ys, zs, candidates, removed, center, R_sensor_world, ranges, el0, az_res, el_res,
                      min_range, max_range, margin_m, margin_frac, ground, bin_range, bin_az, ground_margin,
                      low_height) -> None:
    """Set ``removed[i]`` for each candidate index ``i`` whose world point (``xs``, ``ys``, ``zs``)
    the view (at ``center``, rotated by ``R_sensor_world``) saw through; candidates already removed
    are skipped. The range test: within [``min_range``, ``max_range``] of the sensor, in the image's
    rows, and its pixel's (eroded) range beyond the point's by more than ``margin_m + margin_frac *
    range``. The ground test (``ground``: (2, rings, sectors) lowest and highest z of bins that saw
    bare ground, nan: no say; an empty array: none): in a bin at least ``min_range`` away
    horizontally, more than ``ground_margin`` above its highest return and less than
    ``low_height`` above its lowest."""
    rows, cols = ranges.shape
    max_r2, min_r2 = max_range * max_range, min_range * min_range
    use_ground = ground.shape[1] > 0
    rings, sectors = ground.shape[1], ground.shape[2]
    for c in range(candidates.shape[0]):
        i = candidates[c]
        if removed[i]:
            continue
        dx, dy, dz = xs[i] - center[0], ys[i] - center[1], zs[i] - center[2]
        r2 = dx * dx + dy * dy + dz * dz
        if r2 > max_r2:
            continue
        x = R_sensor_world[0, 0] * dx + R_sensor_world[0, 1] * dy + R_sensor_world[0, 2] * dz
        y = R_sensor_world[1, 0] * dx + R_sensor_world[1, 1] * dy + R_sensor_world[1, 2] * dz
        z = R_sensor_world[2, 0] * dx + R_sensor_world[2, 1] * dy + R_sensor_world[2, 2] * dz
        a = _azimuth(x, y)
        if r2 >= min_r2:
            r = math.sqrt(r2)
            row = int(math.floor((math.asin(min(1.0, max(-1.0, z / r))) - el0) / el_res))
            if 0 <= row < rows:
                measured = ranges[row, int(math.floor(a / az_res)) % cols]
                if measured < np.inf and measured > r + margin_m + margin_frac * r:
                    removed[i] = True
                    continue
        if use_ground:
            rho = math.sqrt(x * x + y * y)
            ring = int(math.floor(rho / bin_range))
            if rho >= min_range and ring < rings:
                sector = int(math.floor(a / bin_az)) % sectors
                lo, hi = ground[0, ring, sector], ground[1, ring, sector]
                if z > hi + ground_margin and z < lo + low_height:  # nan: both false
                    removed[i] = True
