"""2-D occupancy grids from a point map and the sensor's rays, saved as ROS ``map_server`` maps.

A cell is

* **occupied** when at least ``min_points`` map points lie in it between ``height_min`` and
  ``height_max`` above the *local* ground (the robot's height band);
* **free** when a sensor ray crossed it: from each ray source (a keyframe pose with its scan, or a
  trajectory pose with the map points around it) the cells are cleared, per azimuth bin, up to the
  nearest return in the height band (each return widened to a patch ``point_radius`` across, so
  that the gaps between a wall's points let no ray through), or up to the farthest return when the bin holds none (a ray
  that reached the ground or a high wall passed over everything nearer at the robot's height);
  never beyond ``free_range``; one cell short of the hit;
* **unknown** otherwise. Occupied wins over free.

The local ground is a low quantile (``ground_quantile``) of the map's z per ``ground_tile`` tile,
then the minimum over each tile's 3x3 neighbourhood (a tile that only holds a wall or a car roof
takes the street beside it), tiles without points taking the nearest tile's value. No sensor
height or flat-world assumption is needed.

Ray tracing is a polar raster per source: the cells of a window of radius ``free_range`` around
the source are precomputed once (distance, azimuth bin); one source costs one gather and one
compare over the window, with no per-ray loop.

Planning sees obstacles inflated by the robot's radius (:meth:`OccupancyGrid.blocked`, scipy's
Euclidean distance transform). Grids are exported in ``map_server``'s trinary convention
(:func:`write_map_server`): 0 (black) occupied, 254 (white) free, 205 unknown; row 0 of the
array is the lowest y, the PGM's first row the highest, ``origin`` the lower-left corner.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import yaml
from scipy import ndimage

from flockmap.io.atomic import atomic_path, atomic_write_bytes, atomic_write_text
from flockmap.mapping.errors import MappingError
from flockmap.ranges import Count, Fraction, NonNegative, Positive

UNKNOWN, FREE, OCCUPIED = -1, 0, 100  # cell values (nav_msgs/OccupancyGrid's)
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205  # map_server's trinary image values


@dataclass(frozen=True)
class OccupancyParams:
    """2-D occupancy grids (mapping/occupancy.py): cells, height band, rays, robot radius."""

    resolution: Positive = 0.1  # m, cell side
    height_min: NonNegative = 0.2  # m above the local ground: map points from this height ...
    height_max: Positive = 2.0  # m ... to this one occupy their cell (the robot's height band)
    min_points: Count = 1  # map points in the band that make a cell occupied
    ground_tile: Positive = 1.0  # m, tiles of the local ground estimate
    ground_quantile: Fraction = 0.05  # the ground of a tile: this quantile of its points' z
    free_range: Positive = 30.0  # m, rays clear cells up to this horizontal range from their source
    azimuth_bins: Count = 720  # rays are traced per azimuth bin (720: 0.5 degrees)
    point_radius: NonNegative = 0.15  # m, a point in the band stops the rays passing this close (points are a voxel apart)
    ray_spacing: Positive = 2.0  # m, trajectory-only input: one ray source per this much travel
    robot_radius: NonNegative = 0.3  # m, planning inflates obstacles by this plus one cell
    unknown_blocked: bool = True  # planning: unknown cells are obstacles (inflated like occupied ones)
    goal_tolerance: NonNegative = 1.0  # m, experiment table1: a blocked start or goal moves to the nearest free cell within this
    margin: NonNegative = 2.0  # m of grid around the map's extent

    def __post_init__(self):
        if not self.height_min < self.height_max:
            raise MappingError(f"occupancy: need height_min < height_max, got {self.height_min} and {self.height_max}")
        if self.free_range < 2 * self.resolution:
            raise MappingError(f"occupancy: free_range {self.free_range} m must span at least two cells")


@dataclass
class OccupancyGrid:
    """``cells[row, col]``: -1 unknown, 0 free, 100 occupied; row = y, col = x, from ``origin_xy``
    (the lower-left corner of cell (0, 0), world frame)."""

    cells: np.ndarray  # (H, W) int8
    resolution: float
    origin_xy: np.ndarray  # (2,)

    @property
    def shape(self) -> tuple[int, int]:
        return self.cells.shape

    def cell_of(self, xy) -> np.ndarray:
        """(N, 2) int (row, col) of world points (N, 2); may lie outside the grid."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        ij = np.floor((xy - self.origin_xy) / self.resolution).astype(np.int64)
        return ij[:, ::-1]

    def center_of(self, rc) -> np.ndarray:
        """(N, 2) world xy of the centres of cells (N, 2) (row, col)."""
        rc = np.asarray(rc, dtype=np.float64).reshape(-1, 2)
        return self.origin_xy + (rc[:, ::-1] + 0.5) * self.resolution

    def inside(self, rc) -> np.ndarray:
        rc = np.asarray(rc).reshape(-1, 2)
        h, w = self.shape
        return (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)

    def counts(self) -> dict:
        c = self.cells
        return {"occupied": int((c == OCCUPIED).sum()), "free": int((c == FREE).sum()),
                "unknown": int((c == UNKNOWN).sum())}

    def blocked(self, robot_radius: float, unknown_blocked: bool = True) -> np.ndarray:
        """(H, W) bool, the planner's obstacles: cells whose centre lies within ``robot_radius``
        plus one cell of an occupied (and, with ``unknown_blocked``, unknown) cell's centre. The
        extra cell covers the half cell between an obstacle cell's centre and its surface, and the
        half cell of the robot's own cell."""
        obstacle = self.cells == OCCUPIED
        if unknown_blocked:
            obstacle |= self.cells == UNKNOWN
        if not obstacle.any():
            return obstacle
        dist = ndimage.distance_transform_edt(~obstacle, sampling=self.resolution)
        return dist < robot_radius + self.resolution


# ----------------------------------------------------------------------------------- building


def _tile_ground(points: np.ndarray, origin_xy: np.ndarray, shape: tuple[int, int], tile: float,
                 quantile: float) -> np.ndarray:
    """(th, tw) ground height per tile (see the module's docstring)."""
    th, tw = shape
    ij = np.floor((points[:, :2] - origin_xy) / tile).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < tw) & (ij[:, 1] >= 0) & (ij[:, 1] < th)
    key = ij[ok, 1] * tw + ij[ok, 0]
    z = points[ok, 2]
    ground = np.full(th * tw, np.inf)
    if len(key):
        order = np.lexsort((z, key))
        ks, zs = key[order], z[order]
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        counts = np.diff(np.r_[starts, len(ks)])
        ground[ks[starts]] = zs[starts + np.floor(quantile * (counts - 1)).astype(np.int64)]
    ground = ndimage.minimum_filter(ground.reshape(th, tw), size=3, mode="nearest")
    known = np.isfinite(ground)
    if not known.any():
        return np.zeros((th, tw))
    if not known.all():
        idx = ndimage.distance_transform_edt(~known, return_distances=False, return_indices=True)
        ground = ground[tuple(idx)]
    return ground


class OccupancyBuilder:
    """Occupied cells from the map at construction, free cells from every :meth:`add_rays`.

    ``bounds``: ``(xmin, ymin, xmax, ymax)`` of the grid (default: the map's extent plus
    ``margin``), so that grids of several maps of one place can share their cells."""

    def __init__(self, map_points: np.ndarray, params: OccupancyParams = OccupancyParams(),
                 bounds: tuple[float, float, float, float] | None = None):
        pts = np.asarray(map_points, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) == 0:
            raise MappingError("occupancy: the map holds no point")
        p = self.params = params
        res = p.resolution
        if bounds is None:
            lo, hi = pts[:, :2].min(axis=0) - p.margin, pts[:, :2].max(axis=0) + p.margin
        else:
            lo, hi = np.array(bounds[:2], dtype=np.float64), np.array(bounds[2:], dtype=np.float64)
            if not (hi > lo).all():
                raise MappingError(f"occupancy: empty bounds {tuple(bounds)}")
        w, h = np.maximum(np.ceil((hi - lo) / res).astype(int), 1)
        if w * h > 200_000_000:
            raise MappingError(f"occupancy: a {w} x {h} grid at {res:g} m is too large (extent "
                               f"{hi[0] - lo[0]:.0f} x {hi[1] - lo[1]:.0f} m)")
        self.origin_xy = lo
        self.shape = (int(h), int(w))
        tiles = (int(np.ceil(h * res / p.ground_tile)), int(np.ceil(w * res / p.ground_tile)))
        self.ground_tiles = _tile_ground(pts, lo, tiles, p.ground_tile, p.ground_quantile)
        height = pts[:, 2] - self.ground_at(pts[:, :2])
        band = pts[(height >= p.height_min) & (height <= p.height_max)]
        rc = self._cells(band[:, :2])
        ok = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
        count = np.bincount(rc[ok, 0] * w + rc[ok, 1], minlength=h * w).reshape(h, w)
        self.occupied = count >= p.min_points
        self.free = np.zeros(self.shape, dtype=bool)
        self.sources = 0
        # the polar raster: distance and azimuth bin of every cell of a window around a source
        r = int(np.ceil(p.free_range / res))
        off = np.arange(-r, r + 1) * res
        dy, dx = np.meshgrid(off, off, indexing="ij")
        self._win_r = r
        self._win_dist = np.hypot(dx, dy)
        self._win_bin = self._bin(np.arctan2(dy, dx))

    def _cells(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor((xy - self.origin_xy) / self.params.resolution).astype(np.int64)
        return ij[:, ::-1]

    def _bin(self, azimuth: np.ndarray) -> np.ndarray:
        n = self.params.azimuth_bins
        return np.minimum(((azimuth + np.pi) * (n / (2 * np.pi))).astype(np.int64), n - 1)

    def ground_at(self, xy: np.ndarray) -> np.ndarray:
        """Local ground height (m) under world points (N, 2)."""
        th, tw = self.ground_tiles.shape
        ij = np.floor((xy - self.origin_xy) / self.params.ground_tile).astype(np.int64)
        return self.ground_tiles[np.clip(ij[:, 1], 0, th - 1), np.clip(ij[:, 0], 0, tw - 1)]

    def add_rays(self, origin_world: np.ndarray, points_world: np.ndarray) -> None:
        """Clear the cells that the rays from ``origin_world`` (3,) to ``points_world`` (N, 3) crossed."""
        p = self.params
        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return
        o = np.asarray(origin_world, dtype=np.float64).reshape(3)
        d = pts[:, :2] - o[:2]
        rng = np.hypot(d[:, 0], d[:, 1])
        b = self._bin(np.arctan2(d[:, 1], d[:, 0]))
        height = pts[:, 2] - self.ground_at(pts[:, :2])
        in_band = (height >= p.height_min) & (height <= p.height_max)
        n = p.azimuth_bins
        farthest = np.zeros(n)
        np.maximum.at(farthest, b, rng)
        nearest = np.full(n, np.inf)
        rb, bb = rng[in_band], b[in_band]
        if p.point_radius > 0 and len(rb):
            # each band point stands for a patch point_radius wide: it shadows every bin it covers
            half = np.ceil(np.arctan2(p.point_radius, np.maximum(rb, p.point_radius)) * (n / (2 * np.pi))).astype(np.int64)
            reps = 2 * half + 1
            start = np.repeat(np.cumsum(reps) - reps, reps)
            offset = np.arange(reps.sum()) - start - np.repeat(half, reps)
            bb = (np.repeat(bb, reps) + offset) % n
            rb = np.repeat(rb, reps)
        np.minimum.at(nearest, bb, rb)
        reach = np.minimum(np.where(np.isfinite(nearest), nearest, farthest), p.free_range) - p.resolution
        clear = self._win_dist < reach[self._win_bin]
        # paste the window, clipped at the grid's edges
        r = self._win_r
        c0 = self._cells(o[None, :2])[0]
        h, w = self.shape
        r_lo, r_hi = c0[0] - r, c0[0] + r + 1
        k_lo, k_hi = c0[1] - r, c0[1] + r + 1
        gr0, gr1, gk0, gk1 = max(r_lo, 0), min(r_hi, h), max(k_lo, 0), min(k_hi, w)
        if gr0 >= gr1 or gk0 >= gk1:
            return
        self.free[gr0:gr1, gk0:gk1] |= clear[gr0 - r_lo:gr1 - r_lo, gk0 - k_lo:gk1 - k_lo]
        self.sources += 1

    def grid(self) -> OccupancyGrid:
        cells = np.full(self.shape, UNKNOWN, dtype=np.int8)
        cells[self.free] = FREE
        cells[self.occupied] = OCCUPIED
        return OccupancyGrid(cells, self.params.resolution, self.origin_xy.copy())


def build_occupancy(map_points: np.ndarray, ray_sources: Iterable[tuple[np.ndarray, np.ndarray]],
                    params: OccupancyParams = OccupancyParams(),
                    bounds: tuple[float, float, float, float] | None = None) -> OccupancyGrid:
    """The grid of a map (N, 3 world points) and its rays: ``ray_sources`` yields
    ``(origin_world (3,), points_world (M, 3))``, e.g. each keyframe's position and scan."""
    builder = OccupancyBuilder(map_points, params, bounds)
    for origin, points in ray_sources:
        builder.add_rays(origin, points)
    return builder.grid()


def spaced_positions(positions: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of the positions (N, 3) at least ``spacing`` metres of travel apart (the first kept)."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(positions) == 0:
        return np.zeros(0, dtype=np.int64)
    travelled = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))]
    keep, last = [0], 0.0
    for k in range(1, len(positions)):
        if travelled[k] - last >= spacing:
            keep.append(k)
            last = travelled[k]
    return np.array(keep, dtype=np.int64)


def trajectory_ray_sources(map_points: np.ndarray, positions: np.ndarray, params: OccupancyParams = OccupancyParams()):
    """Ray sources when no scans are at hand: every ``ray_spacing`` metres of the trajectory, the
    rays from the pose to the map points within ``free_range`` (a 2-D visibility test against the
    map itself)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(map_points, dtype=np.float64).reshape(-1, 3)
    tree = cKDTree(pts[:, :2])
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    for k in spaced_positions(positions, params.ray_spacing):
        idx = tree.query_ball_point(positions[k, :2], params.free_range)
        yield positions[k], pts[idx]


# ----------------------------------------------------------------------------- map_server files

OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196  # map_saver's defaults


def write_map_server(grid: OccupancyGrid, out_dir: str | Path, name: str = "occupancy",
                     preview: bool = True) -> dict[str, Path]:
    """``NAME.pgm`` + ``NAME.yaml`` (ROS map_server, trinary) and ``NAME.png`` (a preview), atomically."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    image = np.full(grid.shape, PGM_UNKNOWN, dtype=np.uint8)
    image[grid.cells == FREE] = PGM_FREE
    image[grid.cells == OCCUPIED] = PGM_OCCUPIED
    image = np.ascontiguousarray(np.flipud(image))  # the image's first row is the highest y
    h, w = image.shape
    pgm = out_dir / f"{name}.pgm"
    atomic_write_bytes(pgm, f"P5\n# flockmap occupancy grid, {grid.resolution:g} m\n{w} {h}\n255\n".encode() + image.tobytes())
    meta = {"image": pgm.name, "resolution": float(grid.resolution),
            "origin": [float(grid.origin_xy[0]), float(grid.origin_xy[1]), 0.0],
            "negate": 0, "occupied_thresh": OCCUPIED_THRESH, "free_thresh": FREE_THRESH, "mode": "trinary"}
    yml = atomic_write_text(out_dir / f"{name}.yaml", yaml.safe_dump(meta, sort_keys=False))
    paths = {"pgm": pgm, "yaml": yml}
    if preview:
        paths["png"] = write_preview(grid, out_dir / f"{name}.png")
    return paths


def write_preview(grid: OccupancyGrid, path: str | Path, paths_xy: Iterable[np.ndarray] = ()) -> Path:
    """A PNG of the grid (white free, black occupied, grey unknown), north up, paths in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rgb = np.full(grid.shape + (3,), 0.8)
    rgb[grid.cells == FREE] = 1.0
    rgb[grid.cells == OCCUPIED] = 0.0
    h, w = grid.shape
    ox, oy = grid.origin_xy
    extent = (ox, ox + w * grid.resolution, oy, oy + h * grid.resolution)
    fig, ax = plt.subplots(figsize=(8, 8 * h / max(w, 1) + 0.5), dpi=150)
    ax.imshow(rgb, origin="lower", extent=extent, interpolation="nearest")
    for xy in paths_xy:
        ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:red", lw=1.0)
        ax.plot(*xy[0], "o", color="tab:green", ms=4)
        ax.plot(*xy[-1], "s", color="tab:red", ms=4)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"occupancy {grid.resolution:g} m: white free, black occupied, grey unknown")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return Path(path)


def read_map_server(yaml_path: str | Path) -> OccupancyGrid:
    """A map_server map (``.yaml`` naming a binary PGM), read as map_server reads it (trinary and
    scale modes: p = (255 - v) / 255, inverted with ``negate``; > occupied_thresh occupied,
    < free_thresh free)."""
    yaml_path = Path(yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_text())
        image_path = yaml_path.parent / meta["image"]
        res = float(meta["resolution"])
        origin = np.array(meta["origin"][:2], dtype=np.float64)
        negate = int(meta.get("negate", 0))
        occ_t, free_t = float(meta["occupied_thresh"]), float(meta["free_thresh"])
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError, IndexError) as exc:
        raise MappingError(f"{yaml_path}: not a map_server map ({type(exc).__name__}: {exc})") from None
    data = image_path.read_bytes() if image_path.is_file() else b""
    tokens, pos = [], 0
    while len(tokens) < 4 and pos < len(data):
        if data[pos:pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while end < len(data) and not data[end:end + 1].isspace():
            end += 1
        if end > pos:
            tokens.append(data[pos:end].decode("ascii", "replace"))
        pos = end + 1
    if len(tokens) < 4 or tokens[0] != "P5" or tokens[3] != "255":
        raise MappingError(f"{image_path}: not an 8-bit binary PGM")
    w, h = int(tokens[1]), int(tokens[2])
    if len(data) - pos < w * h:
        raise MappingError(f"{image_path}: truncated ({len(data) - pos} of {w * h} pixel bytes)")
    image = np.frombuffer(data[pos:pos + w * h], dtype=np.uint8).reshape(h, w)
    p = image.astype(np.float64) / 255.0 if negate else (255.0 - image) / 255.0
    cells = np.full((h, w), UNKNOWN, dtype=np.int8)
    cells[p > occ_t] = OCCUPIED
    cells[p < free_t] = FREE
    return OccupancyGrid(np.ascontiguousarray(np.flipud(cells)), res, origin)
