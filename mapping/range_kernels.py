"""The range image's per-point loops, compiled (numba): building an image, and the seen-through test.

:mod:`flockmap.mapping.visibility` says what they compute; this module only runs it. In numpy the
same work took several array passes per scan (trigonometry, a sort of pixel keys, gathers) and was
a third of a LiDAR frame's time: on the 100 m world (28k returns a scan, 3.2k registered points,
ten views asked per frame) the range image of a scan took 2.1 ms and the moving-point tests 4.2 ms
a frame. One compiled pass per scan and per view does each point once, in the numpy version's
float32 arithmetic, operation for operation (numba's float32 atan2 and asin are numpy's to the
bit), so the images and verdicts are those of the numpy version.

A motion-distorted sweep (deskewed, with per-point times) takes a second path in both: its rays
start where the sensor was when each point fired (:func:`range_image`, :func:`mark_seen_through`).
Scans without times never touch it, so their arithmetic stays the plain one above.

The functions are compiled on first use and cached beside this file (``cache=True``); they release
the GIL, so the map's final removal judges views on several threads.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_F = np.float32
_TWO_PI_F = np.float32(2.0 * math.pi)
# a sweep taken at one instant: no times, every ray from the frame's origin (pass these)
NO_TIMES = np.zeros(0, dtype=np.float32)
NO_KNOTS = np.zeros(2, dtype=np.float64)
NO_ORIGINS = np.zeros((2, 3), dtype=np.float64)
NO_COLUMN_ORIGINS = np.zeros((0, 3), dtype=np.float32)
SWEEP_ITERATIONS = 2  # origin updates of a motion-distorted view's test at most (mark_seen_through)
_SWEEP_TOL = np.float32(0.02)  # m, an origin update this small ends them (a ray 2 cm off at most)


@njit(cache=True, nogil=True)
def _spherical(x, y, z):
    """(range, elevation, azimuth in [0, 2 pi)) of a float32 point, in float32 (the arithmetic of
    the numpy version these loops replaced, operation for operation: the simulator's rays lie on
    pixel edges, and a different rounding moves them to the neighbouring pixel)."""
    r = np.sqrt(x * x + y * y + z * z)
    e = math.asin(min(_F(1.0), max(_F(-1.0), z / max(r, _F(1e-12)))))
    return r, e, _azimuth(x, y)


@njit(cache=True, nogil=True)
def _azimuth(x, y):
    """Azimuth in [0, 2 pi) of a float32 direction, in float32."""
    a = math.atan2(y, x)
    if a < _F(0.0):
        a = a + _TWO_PI_F
    return a


@njit(cache=True, nogil=True)
def range_image(points: np.ndarray, az_res: float, el_res: float, cols: int, window: int, times, knot_t, knot_o):
    """(image, el0, column origins) of sensor-frame float32 ``points`` (N, 3): the nearest return per
    (elevation row, azimuth column) pixel, row 0 starting at the lowest return's elevation ``el0``,
    then eroded with a ``window`` x ``window`` minimum filter (wrapping in azimuth, nothing beyond
    the first and last rows); inf where no return is near. ``(empty (0, cols), 0.0, ...)`` when no
    point has a range.

    A motion-distorted sweep (``times``: (N,) float32 seconds of each point from the frame's
    time; ``knot_t`` (K,), ``knot_o`` (K, 3): the sensor's origin in this frame at those times):
    each point's ray starts where the sensor was when it fired, so the pixels and ranges are of
    ``point - origin(time)``, and the column origins (cols, 3) say where the sensor was when it
    swept each column (at its returns' mean time; nan: a column without returns). A spinning
    sensor fires a column at once; for one that does not, the mean time is the best single guess.
    Without times the column origins are empty and the arithmetic is the plain one."""
    n = points.shape[0]
    sweep = times.shape[0] > 0
    r = np.empty(n, dtype=np.float32)
    az = np.empty(n, dtype=np.float32)
    el = np.empty(n, dtype=np.float32)
    t_sum = np.zeros(cols if sweep else 0)  # per column, the times of its returns
    t_count = np.zeros(cols if sweep else 0, dtype=np.int64)
    el_lo, el_hi, m = _F(np.inf), _F(-np.inf), 0
    j = 0  # the knot interval of the last point's time: the next point's, mostly
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if sweep:
            j = _interval(knot_t, times[i], j)
            ox, oy, oz = _origin(knot_t, knot_o, times[i], j)
            x, y, z = x - ox, y - oy, z - oz
        ri, e, a = _spherical(x, y, z)
        if not ri > _F(0.0):
            continue
        r[m], el[m], az[m] = ri, e, a
        if sweep:
            col = int(math.floor(np.float64(a) / az_res)) % cols
            t_sum[col] += times[i]
            t_count[col] += 1
        el_lo, el_hi = min(el_lo, e), max(el_hi, e)
        m += 1
    if m == 0:
        return np.full((0, cols), np.inf, dtype=np.float32), 0.0, np.full((0, 3), np.nan, dtype=np.float32)
    rows = int(math.floor(np.float64(el_hi - el_lo) / el_res)) + 1
    img = np.full((rows, cols), np.inf, dtype=np.float32)
    for i in range(m):
        row = min(rows - 1, max(0, int(math.floor(np.float64(el[i] - el_lo) / el_res))))
        col = int(math.floor(np.float64(az[i]) / az_res)) % cols
        if r[i] < img[row, col]:
            img[row, col] = r[i]
    origins = np.full((cols if sweep else 0, 3), np.nan, dtype=np.float32)
    j = 0
    for col in range(origins.shape[0]):
        if t_count[col] > 0:
            s = t_sum[col] / t_count[col]
            j = _interval(knot_t, s, j)
            origins[col, 0], origins[col, 1], origins[col, 2] = _origin(knot_t, knot_o, s, j)
    half = window // 2
    if half > 0:
        img = _erode(img, half)
    return img, np.float64(el_lo), origins


@njit(cache=True, nogil=True)
def _interval(knot_t, s, j):
    """The knot interval ``[knot_t[j], knot_t[j + 1])`` holding ``s`` (the first or last for times
    outside), tried first at the hint ``j``."""
    k = knot_t.shape[0]
    if (j == 0 or knot_t[j] <= s) and (j == k - 2 or s < knot_t[j + 1]):
        return j
    return min(max(np.searchsorted(knot_t, s, side="right") - 1, 0), k - 2)


@njit(cache=True, nogil=True)
def _origin(knot_t, knot_o, s, j):
    """The sensor's origin (float32 x, y, z) at time ``s`` in knot interval ``j``: linear between
    its knots (the first or last interval extrapolated), as the deskewing's translation."""
    alpha = (s - knot_t[j]) / (knot_t[j + 1] - knot_t[j])
    return (_F((1.0 - alpha) * knot_o[j, 0] + alpha * knot_o[j + 1, 0]),
            _F((1.0 - alpha) * knot_o[j, 1] + alpha * knot_o[j + 1, 1]),
            _F((1.0 - alpha) * knot_o[j, 2] + alpha * knot_o[j + 1, 2]))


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
                      low_height, origins) -> None:
    """Set ``removed[i]`` for each candidate index ``i`` whose world point (float32 ``xs``, ``ys``,
    ``zs``) the view (at float32 ``center``, rotated by float32 ``R_sensor_world``) saw through;
    candidates already removed are skipped. The range test: within [``min_range``, ``max_range``]
    of the sensor, in the image's rows, and its pixel's (eroded) range beyond the point's by more
    than ``margin_m + margin_frac * range``. The ground test (``ground``: (2, rings, sectors) lowest
    and highest z of bins that saw bare ground, nan: no say; an empty array: none): in a bin at
    least ``min_range`` away horizontally, more than ``ground_margin`` above its highest return and
    less than ``low_height`` above its lowest. Float32 throughout, as in :func:`_spherical`.

    A motion-distorted view (``origins``: its column origins, :func:`range_image`; (0, 3): none):
    the point is judged along the ray from where the sensor was when it swept the point's column
    (its pixel and range). That column depends on the origin, so it is found by fixed-point
    iteration: the ray from a guessed origin gives a column, that column's origin a better ray,
    up to :data:`SWEEP_ITERATIONS` times or until the origin moves by at most 2 cm. The guess is
    the origin the previous candidate settled on (a scan's points come in sweep order, so mostly
    one step does); each step shrinks the origin's error by the sweep's travel per radian over
    the range (a 10 m/s, 10 Hz spinning sensor at 5 m: 0.03). Measured: without an update (the
    previous candidate's origin as is) 6.2% of a world's static points read as seen through; one
    update gives 0.012%, as two do; the second guards a candidate far from the previous one."""
    rows, cols = ranges.shape
    max_r2 = _F(max_range * max_range)
    el0_f, min_r, max_r = _F(el0), _F(min_range), _F(max_range)
    margin, frac, bin_r = _F(margin_m), _F(margin_frac), _F(bin_range)
    g_margin, low = _F(ground_margin), _F(low_height)
    use_ground = ground.shape[1] > 0
    sweep = origins.shape[0] > 0
    inv_az = 1.0 / az_res
    ox = oy = oz = _F(0.0)  # the sweep's origin for the next candidate (the frame's, at first)
    rings, sectors = ground.shape[1], ground.shape[2]
    R = R_sensor_world
    for c in range(candidates.shape[0]):
        i = candidates[c]
        if removed[i]:
            continue
        dx, dy, dz = xs[i] - center[0], ys[i] - center[1], zs[i] - center[2]
        if not dx * dx + dy * dy + dz * dz <= max_r2:
            continue
        x = R[0, 0] * dx + R[0, 1] * dy + R[0, 2] * dz
        y = R[1, 0] * dx + R[1, 1] * dy + R[1, 2] * dz
        z = R[2, 0] * dx + R[2, 1] * dy + R[2, 2] * dz
        if sweep:  # from the origin the previous candidate settled on (neighbours share columns)
            r, e, a = _spherical(x - ox, y - oy, z - oz)
            for _ in range(SWEEP_ITERATIONS):
                k = min(int(a * inv_az), cols - 1)  # a >= 0: int() floors
                nx, ny, nz = origins[k, 0], origins[k, 1], origins[k, 2]
                if not nx == nx or abs(nx - ox) + abs(ny - oy) + abs(nz - oz) <= _SWEEP_TOL:
                    break  # nan: a column without returns, this origin stays
                ox, oy, oz = nx, ny, nz
                r, e, a = _spherical(x - ox, y - oy, z - oz)
            a_here = _azimuth(x, y) if use_ground else a
        else:
            r, e, a = _spherical(x, y, z)
            a_here = a  # the ground bins are around the frame's origin
        row = int(math.floor(np.float64(e - el0_f) / el_res))
        if 0 <= row < rows and min_r <= r <= max_r:
            measured = ranges[row, int(math.floor(np.float64(a) / az_res)) % cols]
            if measured < np.inf and measured > (r + margin) + frac * r:
                removed[i] = True
                continue
        if use_ground:
            rho = np.sqrt(x * x + y * y)
            ring = int(math.floor(rho / bin_r))
            if rho >= min_r and ring < rings:
                sector = int(math.floor(np.float64(a_here) / bin_az)) % sectors
                lo, hi = ground[0, ring, sector], ground[1, ring, sector]
                if z > hi + g_margin and z < lo + low:  # nan: both false
                    removed[i] = True


@njit(cache=True, nogil=True)
def bin_extremes(points, bin_r, bin_az, min_r, rings, sectors):
    """(lowest z, highest z, count) per horizontal polar bin (``ring * sectors + sector``) of the
    sensor-frame float64 ``points`` (the origin itself left out), for the ground bins of
    :func:`flockmap.mapping.visibility._ground_bins`, in float64 as the numpy version it replaced
    (a dozen calls and two ``ufunc.at``, each waiting for the GIL on the back end's thread)."""
    nb = rings * sectors
    lo = np.full(nb, np.inf)
    hi = np.full(nb, -np.inf)
    count = np.zeros(nb, dtype=np.int64)
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if not x * x + y * y + z * z > 0.0:
            continue
        rho = np.sqrt(x * x + y * y)
        ring = int(math.floor(rho / bin_r))
        if not (rho >= min_r and ring < rings):
            continue
        az = math.atan2(y, x)
        if az < 0.0:
            az += 2.0 * np.pi
        b = ring * sectors + int(math.floor(az / bin_az)) % sectors
        lo[b] = min(lo[b], z)
        hi[b] = max(hi[b], z)
        count[b] += 1
    return lo, hi, count
