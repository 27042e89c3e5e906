"""The RGB-D simulator's indoor scene: a seeded, furnished room of ``ROOM_SIZE`` metres.

World frame: z up, floor at z = 0, the room centred on the origin in x and y
(x in [-4, 4], y in [-3, 3], ceiling at 3 m). The room is a floor, a ceiling and four walls
(boxes outside the free space, their inner faces on the room's boundary), with, per seed:

* along each wall (outside the corners), a row of shelf units (side panels, boards, books),
  stacks of boxes and tables (top and four legs), none deeper than :data:`MAX_FURNITURE_DEPTH`;
* pillars (square or round, floor to ceiling) in two of the four corners.

So the middle of the room, where the handheld loop runs, stays free. Every object is a
:class:`~flockmap.simulator.world.WorldObject` with a base colour; :meth:`Room.albedo` modulates it
with the procedural texture of :mod:`flockmap.simulator.texture` at the hit point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from flockmap.simulator import texture
from flockmap.simulator.world import Footprint, ObjectScene, WorldObject, _box

ROOM_SIZE = (8.0, 6.0, 3.0)  # x, y, z extent, metres
WALL = 0.1  # m, thickness of walls, floor and ceiling slabs
CORNER_KEEP = 1.1  # m of each wall end kept free of furniture (the corners hold the pillars)
MAX_FURNITURE_DEPTH = 0.8  # m, how far furniture reaches into the room from its wall
_KINDS = ("shelf", "boxes", "table", "gap")
_KIND_P = (0.3, 0.35, 0.2, 0.15)


@dataclass
class Room(ObjectScene):
    seed: int
    size: tuple[float, float, float]
    objects: list[WorldObject]

    @property
    def half_extent(self) -> np.ndarray:
        """(hx, hy): the free space is |x| <= hx, |y| <= hy, 0 <= z <= height."""
        return np.array(self.size[:2]) / 2.0

    def albedo(self, points: np.ndarray, object_id: np.ndarray) -> np.ndarray:
        """(N,3) textured colour in [0, 1] of surface points (N,3) on objects ``object_id`` (N,)."""
        base = np.array([o.color for o in self.objects])[object_id]
        salt = np.uint64(self.seed) * np.uint64(1_000_003) + object_id.astype(np.uint64) * np.uint64(101)
        return texture.albedo(points, base, salt)


class _Builder:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.objects: list[WorldObject] = []

    def add(self, kind: str, mesh: o3d.geometry.TriangleMesh, color, footprint: Footprint | None) -> None:
        self.objects.append(WorldObject(len(self.objects), kind, mesh, 0.5, tuple(float(c) for c in color), footprint))

    def box(self, kind: str, lo, hi, color, footprint: bool = True) -> None:
        fp = Footprint("rect", (lo[0], lo[1], hi[0], hi[1])) if footprint else None
        self.add(kind, _box(*lo, *hi), color, fp)

    def color(self, lo: float = 0.25, hi: float = 0.95) -> np.ndarray:
        return self.rng.uniform(lo, hi, size=3)


def _wall_frame(side: str, hx: float, hy: float):
    """For a wall: (along-wall range, map (a, d) -> (x, y)) with d the distance into the room."""
    if side in ("+x", "-x"):
        sign = 1.0 if side == "+x" else -1.0
        return (-hy, hy), lambda a, d: (sign * (hx - d), a)
    sign = 1.0 if side == "+y" else -1.0
    return (-hx, hx), lambda a, d: (a, sign * (hy - d))


def _rect(to_xy, a0: float, a1: float, d0: float, d1: float) -> tuple[float, float, float, float]:
    (xa, ya), (xb, yb) = to_xy(a0, d0), to_xy(a1, d1)
    return min(xa, xb), min(ya, yb), max(xa, xb), max(ya, yb)


def _shelf(b: _Builder, to_xy, a0: float, a1: float) -> None:
    depth, height, t = 0.35, b.rng.uniform(1.4, 1.95), 0.03
    frame_color = b.color(0.3, 0.8)
    for a in (a0, a1 - t):  # side panels
        sx0, sy0, sx1, sy1 = _rect(to_xy, a, a + t, 0.0, depth)
        b.box("shelf", (sx0, sy0, 0.0), (sx1, sy1, height), frame_color)
    boards = int(b.rng.integers(3, 6))
    levels = np.linspace(0.05, height - t, boards)
    for k, z in enumerate(levels):
        bx0, by0, bx1, by1 = _rect(to_xy, a0 + t, a1 - t, 0.0, depth)
        b.box("shelf", (bx0, by0, z), (bx1, by1, z + t), frame_color)
        if k == len(levels) - 1:
            break
        a = a0 + t + b.rng.uniform(0.0, 0.1)
        room_above = levels[k + 1] - z - t
        while True:  # books and boxes on the board
            w = b.rng.uniform(0.04, 0.25)
            if a + w > a1 - t - 0.01:
                break
            h = b.rng.uniform(0.4, 0.95) * room_above
            d = b.rng.uniform(0.15, depth - 0.02)
            ix0, iy0, ix1, iy1 = _rect(to_xy, a, a + w, 0.01, d)
            b.box("book", (ix0, iy0, z + t), (ix1, iy1, z + t + h), b.color(), footprint=False)
            a += w + b.rng.uniform(0.0, 0.12)


def _boxes(b: _Builder, to_xy, a0: float, a1: float) -> None:
    d = b.rng.uniform(0.35, 0.7)
    h = b.rng.uniform(0.3, 0.8)
    x0, y0, x1, y1 = _rect(to_xy, a0, a1, 0.0, d)
    b.box("box", (x0, y0, 0.0), (x1, y1, h), b.color())
    if b.rng.random() < 0.6:  # a smaller box on top
        w = (a1 - a0) * b.rng.uniform(0.4, 0.8)
        s = a0 + b.rng.uniform(0.0, a1 - a0 - w)
        tx0, ty0, tx1, ty1 = _rect(to_xy, s, s + w, 0.05, d * b.rng.uniform(0.5, 0.9))
        b.box("box", (tx0, ty0, h), (tx1, ty1, h + b.rng.uniform(0.2, 0.45)), b.color(), footprint=False)


def _table(b: _Builder, to_xy, a0: float, a1: float) -> None:
    d, h, top, leg = b.rng.uniform(0.6, MAX_FURNITURE_DEPTH), b.rng.uniform(0.7, 0.78), 0.04, 0.05
    color = b.color(0.3, 0.7)
    x0, y0, x1, y1 = _rect(to_xy, a0, a1, 0.05, d)
    b.box("table", (x0, y0, h - top), (x1, y1, h), color)
    for lx, ly in ((x0, y0), (x1 - leg, y0), (x0, y1 - leg), (x1 - leg, y1 - leg)):
        b.box("table", (lx, ly, 0.0), (lx + leg, ly + leg, h - top), color, footprint=False)
    if b.rng.random() < 0.7:  # something on the table
        w = b.rng.uniform(0.2, 0.4)
        s = b.rng.uniform(a0 + 0.05, a1 - w - 0.05)
        ox0, oy0, ox1, oy1 = _rect(to_xy, s, s + w, 0.1, 0.1 + b.rng.uniform(0.15, 0.35))
        b.box("box", (ox0, oy0, h), (ox1, oy1, h + b.rng.uniform(0.1, 0.35)), b.color(), footprint=False)


_WIDTHS = {"shelf": (0.8, 1.6), "boxes": (0.4, 0.9), "table": (1.0, 1.6), "gap": (0.3, 0.8)}
_PLACE = {"shelf": _shelf, "boxes": _boxes, "table": _table}


def _furnish_wall(b: _Builder, side: str, hx: float, hy: float) -> None:
    (lo, hi), to_xy = _wall_frame(side, hx, hy)
    a = lo + CORNER_KEEP + b.rng.uniform(0.0, 0.4)
    end = hi - CORNER_KEEP
    while True:
        kind = _KINDS[int(b.rng.choice(len(_KINDS), p=_KIND_P))]
        width = b.rng.uniform(*_WIDTHS[kind])
        if a + width > end:
            break
        if kind != "gap":
            _PLACE[kind](b, to_xy, a, a + width)
        a += width + b.rng.uniform(0.15, 0.6)


def _pillar(b: _Builder, cx: float, cy: float, height: float) -> None:
    color = b.color(0.5, 0.9)
    if b.rng.random() < 0.5:
        r = b.rng.uniform(0.15, 0.22)
        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=height, resolution=24, split=1)
        mesh.translate((cx, cy, height / 2.0))
        b.add("pillar", mesh, color, Footprint("circle", (cx, cy, r)))
    else:
        h = b.rng.uniform(0.15, 0.22)
        b.box("pillar", (cx - h, cy - h, 0.0), (cx + h, cy + h, height), color)


def generate_room(seed: int) -> Room:
    """The furnished room of one seed; the same seed gives the same room."""
    rng = np.random.default_rng([seed, 404])
    b = _Builder(rng)
    sx, sy, sz = ROOM_SIZE
    hx, hy = sx / 2.0, sy / 2.0
    b.box("floor", (-hx - WALL, -hy - WALL, -WALL), (hx + WALL, hy + WALL, 0.0), (0.55, 0.42, 0.3), footprint=False)
    b.box("ceiling", (-hx - WALL, -hy - WALL, sz), (hx + WALL, hy + WALL, sz + WALL), (0.85, 0.85, 0.82),
          footprint=False)
    wall_color = rng.uniform(0.6, 0.9, size=3)
    for lo, hi in (((hx, -hy - WALL), (hx + WALL, hy + WALL)), ((-hx - WALL, -hy - WALL), (-hx, hy + WALL)),
                   ((-hx, hy), (hx, hy + WALL)), ((-hx, -hy - WALL), (hx, -hy))):
        b.box("wall", (*lo, 0.0), (*hi, sz), wall_color * rng.uniform(0.85, 1.0, size=3))
    for side in ("+x", "+y", "-x", "-y"):
        _furnish_wall(b, side, hx, hy)
    corners = rng.choice(4, size=2, replace=False)
    for c in sorted(corners.tolist()):
        ix, iy = (1.0 if c & 1 else -1.0), (1.0 if c & 2 else -1.0)
        inset = rng.uniform(0.6, 0.9, size=2)
        _pillar(b, ix * (hx - inset[0]), iy * (hy - inset[1]), sz)
    return Room(seed=seed, size=ROOM_SIZE, objects=b.objects)
