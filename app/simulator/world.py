"""The simulated world: a procedural, seeded city of blocks, streets and street furniture.

The world is a ``size`` x ``size`` metre square centred on the origin, z up, ground at z = 0:

* a ground slab and four perimeter walls;
* a grid of street centre lines (``WorldLayout.lines`` per axis, inner lines jittered so that
  no two blocks are alike); the cells between them hold one or two buildings each, with random
  setbacks, splits (alleys) and heights of 4-15 m;
* boxes (cars, containers) and poles (thin cylinders) along the street sides, kept out of the
  driving corridor and out of the intersections where the tour rounds its corners.

The world is a list of :class:`WorldObject`. Each object keeps its own mesh, reflectivity and a
2-D footprint (used for exact clearance checks); :meth:`World.mesh` merges them into one
triangle mesh with a per-triangle object id, and :meth:`World.raycast` casts rays against it with
one ``RaycastingScene`` that every sensor (the LiDAR now, an RGB-D camera later) shares. All
objects are static today; ``WorldObject.dynamic`` marks the ones a later moving-object feature
would re-pose per frame (the static scene would then be joined by a per-frame one).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import open3d as o3d

GROUND_ID = 0  # the ground is always object 0


@dataclass(frozen=True)
class WorldLayout:
    """Street geometry of one world size (metres)."""

    lines: int  # street centre lines per axis (even, so the tour can visit every intersection)
    margin: float  # from the perimeter wall to the outermost street centre line
    street_half_width: float  # from a street centre line to the nearest building edge (min)
    corner_setback: float  # the tour's corner blends start this far before an intersection centre
    line_jitter: float  # inner centre lines move by up to this much (non-repetitive blocks)
    lane_half_width: float = 2.1  # furniture stays this far from a street centre line


LAYOUTS: dict[int, WorldLayout] = {
    50: WorldLayout(lines=4, margin=5.0, street_half_width=3.0, corner_setback=4.0, line_jitter=1.0),
    100: WorldLayout(lines=6, margin=6.0, street_half_width=3.5, corner_setback=5.0, line_jitter=1.5),
    150: WorldLayout(lines=8, margin=7.0, street_half_width=4.0, corner_setback=6.0, line_jitter=2.0),
}

BUILDING_HEIGHT_RANGE = (4.0, 15.0)
WALL_HEIGHT = 3.0
WALL_THICKNESS = 0.3


@dataclass(frozen=True)
class Footprint:
    """The 2-D outline of an obstacle: an axis-aligned rectangle or a circle."""

    kind: str  # "rect" | "circle"
    params: tuple[float, ...]  # rect: (xmin, ymin, xmax, ymax); circle: (cx, cy, radius)

    def signed_distance(self, xy: np.ndarray) -> np.ndarray:
        """Signed horizontal distance (m) from Nx2 points to this outline; negative inside."""
        x, y = xy[:, 0], xy[:, 1]
        if self.kind == "circle":
            cx, cy, r = self.params
            return np.hypot(x - cx, y - cy) - r
        x0, y0, x1, y1 = self.params
        dx = np.maximum(np.maximum(x0 - x, x - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - y, y - y1), 0.0)
        outside = np.hypot(dx, dy)
        inside = np.minimum(np.minimum(x - x0, x1 - x), np.minimum(y - y0, y1 - y))
        return np.where(outside > 0.0, outside, -inside)


@dataclass
class WorldObject:
    """One thing in the world, its mesh in world coordinates."""

    id: int
    kind: str  # "ground" | "wall" | "building" | "box" | "pole"
    mesh: o3d.geometry.TriangleMesh
    reflectivity: float  # in (0, 1]: LiDAR intensity = reflectivity * |cos(incidence)|
    color: tuple[float, float, float]  # RGB in [0, 1], for world.ply and renderers
    footprint: Footprint | None  # None for the ground (the robot drives on it)
    dynamic: bool = False  # reserved for moving objects; every object is static today


@dataclass(frozen=True)
class RayHits:
    """First hits of a batch of rays; misses have ``t = inf`` and ``object_id = -1``."""

    t: np.ndarray  # (N,) float32, distance along the (unit) ray direction
    object_id: np.ndarray  # (N,) int32
    normal: np.ndarray  # (N, 3) float32, geometric normal of the hit triangle (either side)


class ObjectScene:
    """Static objects merged into one mesh and one raycasting scene, shared by every sensor.

    Subclasses hold ``objects`` (a list of :class:`WorldObject`, ids = list positions); the merged
    mesh, the per-triangle object ids and the ``RaycastingScene`` are built once, on first use.
    """

    objects: list[WorldObject]
    _mesh: o3d.geometry.TriangleMesh | None = None
    _tri_ids: np.ndarray | None = None
    _scene: o3d.t.geometry.RaycastingScene | None = None

    @property
    def obstacles(self) -> list[WorldObject]:
        return [o for o in self.objects if o.footprint is not None]

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """Signed horizontal distance (m) from Nx2 points to the nearest obstacle (all but the
        ground); negative inside one. Horizontal distance never exceeds the 3-D distance, so this
        is a conservative clearance for a robot of any height."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        best = np.full(len(xy), np.inf)
        for obj in self.obstacles:
            best = np.minimum(best, obj.footprint.signed_distance(xy))
        return best

    def mesh(self) -> o3d.geometry.TriangleMesh:
        """All objects merged into one mesh with vertex colours (built once)."""
        if self._mesh is None:
            self._build_merged()
        return self._mesh

    @property
    def triangle_object_ids(self) -> np.ndarray:
        """(T,) int32: the object id of every triangle of :meth:`mesh`."""
        if self._tri_ids is None:
            self._build_merged()
        return self._tri_ids

    @cached_property
    def reflectivity(self) -> np.ndarray:
        """(num_objects,) float32 reflectivity indexed by object id."""
        refl = np.zeros(len(self.objects), dtype=np.float32)
        for obj in self.objects:
            refl[obj.id] = obj.reflectivity
        return refl

    def _build_merged(self) -> None:
        verts, tris, cols, ids = [], [], [], []
        offset = 0
        for obj in self.objects:
            v = np.asarray(obj.mesh.vertices, dtype=np.float64)
            f = np.asarray(obj.mesh.triangles, dtype=np.int64)
            verts.append(v)
            tris.append(f + offset)
            cols.append(np.tile(np.asarray(obj.color, dtype=np.float64), (len(v), 1)))
            ids.append(np.full(len(f), obj.id, dtype=np.int32))
            offset += len(v)
        mesh = o3d.geometry.TriangleMesh()
        mesh.vertices = o3d.utility.Vector3dVector(np.concatenate(verts))
        mesh.triangles = o3d.utility.Vector3iVector(np.concatenate(tris).astype(np.int32))
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.concatenate(cols))
        self._mesh = mesh
        self._tri_ids = np.concatenate(ids)

    def scene(self) -> o3d.t.geometry.RaycastingScene:
        """The static raycasting scene (built once, shared by every sensor)."""
        if self._scene is None:
            mesh = self.mesh()
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                o3d.core.Tensor(np.asarray(mesh.triangles, dtype=np.uint32)),
            )
            self._scene = scene
        return self._scene

    def raycast(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """First hits of rays (Nx3 origins, Nx3 directions, world frame).

        ``t`` is in units of each direction's length: unit directions give distances, camera rays
        ``(x/z, y/z, 1)`` give depth along the optical axis."""
        rays = np.empty((len(directions), 6), dtype=np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = directions
        out = self.scene().cast_rays(o3d.core.Tensor(rays))
        t = out["t_hit"].numpy()
        hit = np.isfinite(t)
        prim = out["primitive_ids"].numpy()
        obj = np.full(len(t), -1, dtype=np.int32)
        obj[hit] = self.triangle_object_ids[prim[hit]]
        return RayHits(t=t, object_id=obj, normal=out["primitive_normals"].numpy())


@dataclass
class World(ObjectScene):
    size_m: int
    seed: int
    layout: WorldLayout
    grid_x: np.ndarray  # street centre lines x = grid_x[i] (vertical streets)
    grid_y: np.ndarray  # street centre lines y = grid_y[j] (horizontal streets)
    objects: list[WorldObject]
    _mesh: o3d.geometry.TriangleMesh | None = field(default=None, repr=False)
    _tri_ids: np.ndarray | None = field(default=None, repr=False)
    _scene: o3d.t.geometry.RaycastingScene | None = field(default=None, repr=False)

    # -- geometry -------------------------------------------------------------------------------
    def intersection(self, i: int, j: int) -> np.ndarray:
        """xy of the intersection of vertical street ``i`` and horizontal street ``j``."""
        return np.array([self.grid_x[i], self.grid_y[j]])


# -- generation -----------------------------------------------------------------------------------


def _box(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float) -> o3d.geometry.TriangleMesh:
    mesh = o3d.geometry.TriangleMesh.create_box(width=x1 - x0, height=y1 - y0, depth=z1 - z0)
    mesh.translate((x0, y0, z0))
    return mesh


def _pole(cx: float, cy: float, radius: float, height: float) -> o3d.geometry.TriangleMesh:
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=height, resolution=12, split=1)
    mesh.translate((cx, cy, height / 2.0))
    return mesh


def _grey(rng: np.random.Generator, lo: float, hi: float) -> tuple[float, float, float]:
    base = rng.uniform(lo, hi)
    tint = rng.uniform(-0.05, 0.05, size=3)
    return tuple(float(c) for c in np.clip(base + tint, 0.0, 1.0))


class _Builder:
    def __init__(self) -> None:
        self.objects: list[WorldObject] = []

    def add(self, kind, mesh, reflectivity, color, footprint) -> None:
        self.objects.append(WorldObject(len(self.objects), kind, mesh, float(reflectivity), color, footprint))

    def rect(self, kind, rng, x0, y0, x1, y1, z1, refl) -> None:
        self.add(kind, _box(x0, y0, 0.0, x1, y1, z1), refl, _grey(rng, 0.3, 0.8), Footprint("rect", (x0, y0, x1, y1)))


def _grid_lines(layout: WorldLayout, size: float, rng: np.random.Generator, jitter: bool = True) -> np.ndarray:
    lo, hi = -size / 2.0 + layout.margin, size / 2.0 - layout.margin
    lines = np.linspace(lo, hi, layout.lines)
    if jitter:
        lines[1:-1] += rng.uniform(-layout.line_jitter, layout.line_jitter, size=layout.lines - 2)
    return lines


def _buildings(b: _Builder, rng: np.random.Generator, x0: float, y0: float, x1: float, y1: float) -> None:
    """One or two buildings on the block [x0, x1] x [y0, y1] (already inside the streets)."""
    sb = rng.uniform(0.0, 1.5, size=4) * (rng.random(4) < 0.7)  # setbacks: -x, -y, +x, +y
    x0, y0, x1, y1 = x0 + sb[0], y0 + sb[1], x1 - sb[2], y1 - sb[3]
    parts = [(x0, y0, x1, y1)]
    long_x = (x1 - x0) >= (y1 - y0)
    length = (x1 - x0) if long_x else (y1 - y0)
    if length > 6.0 and rng.random() < 0.6:  # an alley splits the block in two
        gap = rng.uniform(1.0, 2.5)
        cut = (x0 if long_x else y0) + rng.uniform(0.35, 0.65) * length
        if long_x:
            parts = [(x0, y0, cut - gap / 2, y1), (cut + gap / 2, y0, x1, y1)]
        else:
            parts = [(x0, y0, x1, cut - gap / 2), (x0, cut + gap / 2, x1, y1)]
    for px0, py0, px1, py1 in parts:
        shrink = rng.uniform(0.0, 0.8, size=4) * (rng.random(4) < 0.4)
        px0, py0, px1, py1 = px0 + shrink[0], py0 + shrink[1], px1 - shrink[2], py1 - shrink[3]
        if px1 - px0 < 1.5 or py1 - py0 < 1.5:
            continue
        height = rng.uniform(*BUILDING_HEIGHT_RANGE)
        b.rect("building", rng, px0, py0, px1, py1, height, rng.uniform(0.2, 0.8))


def _furniture(b: _Builder, rng: np.random.Generator, layout: WorldLayout, along_lo: float,
               along_hi: float, centre: float, horizontal: bool) -> None:
    """Boxes and poles on both sides of one street segment, outside the driving corridor."""
    keep_out = layout.corner_setback + 0.5  # from the intersection centres (the tour's corner blends)
    lo, hi = along_lo + keep_out, along_hi - keep_out
    if hi - lo < 1.0:
        return
    lane = layout.lane_half_width
    outer = layout.street_half_width
    for side in (-1.0, 1.0):
        for _ in range(int(rng.integers(0, 3))):  # boxes: cars, containers, bins
            length = min(rng.uniform(1.0, 4.5), hi - lo)
            depth = rng.uniform(0.8, 1.8)
            height = rng.uniform(0.8, 2.5)
            a0 = rng.uniform(lo, hi - length)
            inner = lane + rng.uniform(0.0, 0.5)
            c0, c1 = sorted((centre + side * inner, centre + side * (inner + depth)))
            if horizontal:
                bx = (a0, c0, a0 + length, c1)
            else:
                bx = (c0, a0, c1, a0 + length)
            b.add("box", _box(bx[0], bx[1], 0.0, bx[2], bx[3], height), rng.uniform(0.3, 0.9),
                  _grey(rng, 0.2, 0.9), Footprint("rect", bx))
        for _ in range(int(rng.integers(0, 3))):  # poles: lamps, signs, trees
            radius = rng.uniform(0.08, 0.2)
            height = rng.uniform(2.5, 7.0)
            a = rng.uniform(lo, hi)
            lateral = centre + side * rng.uniform(lane + radius, outer + 0.3)
            cx, cy = (a, lateral) if horizontal else (lateral, a)
            b.add("pole", _pole(cx, cy, radius, height), rng.uniform(0.4, 0.9),
                  _grey(rng, 0.1, 0.5), Footprint("circle", (cx, cy, radius)))


REPEAT_BLOCK_STREAM, REPEAT_STREET_STREAM = 404, 405


def generate_world(size: int, seed: int, repetitive: bool = False) -> World:
    """The world of one size and seed; the same arguments give the same world.

    ``repetitive``: a regular street grid (no jitter) whose blocks are all alike and whose street
    segments carry the same furniture (each block and segment draws from the same fresh
    ``default_rng([seed, 404])`` / ``([seed, 405])``): the hard case for place recognition,
    where many places look the same and only the perimeter tells them apart.
    """
    if size not in LAYOUTS:
        raise ValueError(f"world size must be one of {sorted(LAYOUTS)}, got {size}")
    layout = LAYOUTS[size]
    rng = np.random.default_rng(seed)
    half = size / 2.0
    b = _Builder()

    ground = _box(-half - 1.0, -half - 1.0, -0.2, half + 1.0, half + 1.0, 0.0)
    b.add("ground", ground, 0.2, (0.35, 0.35, 0.37), None)
    t = WALL_THICKNESS
    for x0, y0, x1, y1 in [(-half, -half, half, -half + t), (-half, half - t, half, half),
                           (-half, -half + t, -half + t, half - t), (half - t, -half + t, half, half - t)]:
        b.add("wall", _box(x0, y0, 0.0, x1, y1, WALL_HEIGHT), 0.5, (0.6, 0.55, 0.5),
              Footprint("rect", (x0, y0, x1, y1)))

    gx = _grid_lines(layout, size, rng, jitter=not repetitive)
    gy = _grid_lines(layout, size, rng, jitter=not repetitive)
    h = layout.street_half_width

    def block_rng() -> np.random.Generator:
        return np.random.default_rng([seed, REPEAT_BLOCK_STREAM]) if repetitive else rng

    def street_rng() -> np.random.Generator:
        return np.random.default_rng([seed, REPEAT_STREET_STREAM]) if repetitive else rng

    for i in range(layout.lines - 1):
        for j in range(layout.lines - 1):
            _buildings(b, block_rng(), gx[i] + h, gy[j] + h, gx[i + 1] - h, gy[j + 1] - h)
    for j in range(layout.lines):  # horizontal streets y = gy[j]
        for i in range(layout.lines - 1):
            _furniture(b, street_rng(), layout, gx[i], gx[i + 1], gy[j], horizontal=True)
    for i in range(layout.lines):  # vertical streets x = gx[i]
        for j in range(layout.lines - 1):
            _furniture(b, street_rng(), layout, gy[j], gy[j + 1], gx[i], horizontal=False)
    return World(size_m=size, seed=seed, layout=layout, grid_x=gx, grid_y=gy, objects=b.objects)
