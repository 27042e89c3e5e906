"""Moving vehicles and pedestrians on the streets of the simulated city (``simulate --dynamic F``).

Movers
    * **cars** (boxes 3.8-4.8 x 1.7-1.9 x 1.4-1.8 m) drive closed rectangular loops over the
      street grid (a random pair of vertical and of horizontal street lines), in the right-hand
      lane (1.5 m off the centre line, the side the robot's centre-line tour leaves free), at a
      constant 5-12 m/s; the box turns on the spot at each corner.
    * **pedestrians** (cylinders r 0.25-0.35 m, 1.6-1.9 m tall) walk back and forth along one
      street segment between two intersections, on a sidewalk (0.4 m inside the building line),
      at 1.0-1.5 m/s.

    Each mover starts at a random phase; a mover that would come within ``ROBOT_CLEARANCE_M`` of
    the robot's sensor at some scan time draws a new phase (up to ``PHASE_TRIES`` times) and is
    dropped when none fits, so no scan is cast from inside a mover.

How many
    ``build_movers(..., fraction=F)`` draws a seeded pool (cars and pedestrians 1:2, streams
    ``default_rng([seed, 303, ...])``, independent of every other stream so a static run's bytes
    do not change) and keeps its shortest prefix whose mean fraction of returns on movers, over
    ``CALIBRATION_SCANS`` scans spread over the run, reaches ``F`` (bisection on the prefix
    length). The fraction actually measured over the written scans goes into ``meta.yaml``.

Raycasting
    A scan is cast against the shared static scene and against a second, per-scan scene holding
    only the movers at the scan's time; a ray's return is the nearer of the two hits. This is
    cheaper than rebuilding a scene of the whole world with the movers every scan (measured in
    the README: ``bench``-free, a few ms per scan either way on the 50 m world, the two-scene
    way grows with the movers only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from flockmap.simulator.world import RayHits, World

MOVER_STREAM = 303
CAR_SPEED = (5.0, 12.0)  # m/s
PEDESTRIAN_SPEED = (1.0, 1.5)  # m/s
LANE_OFFSET_M = 1.5  # car centre from the street centre line (right-hand traffic)
SIDEWALK_INSET_M = 0.4  # pedestrian centre inside the building line
ROBOT_CLEARANCE_M = 0.6  # a mover's outline keeps at least this far from the sensor
PHASE_TRIES = 20
POOL_SIZE = 600  # candidate movers drawn (cars : pedestrians = 1 : 2)
CALIBRATION_SCANS = 24
CAR_REFLECTIVITY = (0.3, 0.9)
PEDESTRIAN_REFLECTIVITY = (0.2, 0.6)


@dataclass(frozen=True)
class Mover:
    """One moving object: a closed path (``loop``) or a back-and-forth one, at constant speed."""

    id: int
    kind: str  # "car" | "pedestrian"
    path: np.ndarray  # (P, 2) polyline vertices; a loop's last vertex equals its first
    loop: bool  # True: drive round the loop; False: walk to the end and back
    speed: float  # m/s
    phase: float  # m of path travelled at t = 0
    size: tuple[float, float, float]  # car: length, width, height; pedestrian: diameter, diameter, height
    reflectivity: float

    @property
    def length(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.path, axis=0), axis=1)))

    def state(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, 2) centre xy and (T,) heading (rad) at times ``t``."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        seg = np.diff(self.path, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        total = cum[-1]
        s = self.phase + self.speed * t
        if self.loop:
            s = np.mod(s, total)
            backwards = np.zeros(len(t), dtype=bool)
        else:  # a triangle wave over [0, total]
            s = np.mod(s, 2.0 * total)
            backwards = s > total
            s = np.where(backwards, 2.0 * total - s, s)
        k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
        xy = self.path[k] + seg[k] * ((s - cum[k]) / seg_len[k])[:, None]
        heading = np.arctan2(seg[k, 1], seg[k, 0]) + np.where(backwards, np.pi, 0.0)
        return xy, heading

    def clearance(self, xy_mover: np.ndarray, heading: np.ndarray, xy_robot: np.ndarray) -> np.ndarray:
        """(T,) horizontal distance from the robot's sensor to this mover's outline (negative inside)."""
        d = xy_robot - xy_mover
        if self.kind == "pedestrian":
            return np.linalg.norm(d, axis=1) - self.size[0] / 2.0
        c, s = np.cos(heading), np.sin(heading)
        local = np.abs(np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]))
        excess = local - np.array([self.size[0] / 2.0, self.size[1] / 2.0])
        outside = np.linalg.norm(np.maximum(excess, 0.0), axis=1)
        return np.where(outside > 0.0, outside, np.max(excess, axis=1))

    def footprint_corners(self, xy: np.ndarray, heading: float) -> np.ndarray:
        """(4, 2) corners of a car's outline at one pose (plots)."""
        L, W = self.size[0] / 2.0, self.size[1] / 2.0
        c, s = np.cos(heading), np.sin(heading)
        local = np.array([[L, W], [-L, W], [-L, -W], [L, -W]])
        return xy + local @ np.array([[c, s], [-s, c]])


def _template(m: Mover) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) in the mover's frame (centre of its base at the origin, x forward) and triangles."""
    if m.kind == "car":
        L, W, H = m.size
        mesh = o3d.geometry.TriangleMesh.create_box(width=L, height=W, depth=H)
        mesh.translate((-L / 2.0, -W / 2.0, 0.0))
    else:
        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=m.size[0] / 2.0, height=m.size[2], resolution=12, split=1)
        mesh.translate((0.0, 0.0, m.size[2] / 2.0))
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64)


class MoverSet:
    """The movers of a run: their poses at any time, their meshes, and rays cast against them."""

    def __init__(self, movers: list[Mover], id_offset: int, cache: dict | None = None):
        self.movers = movers
        self._cache = cache  # time -> ((M', 2) xy, (M',) heading) of movers[:M'] (M' >= M), precomputed
        self.id_offset = id_offset  # a return on mover m gets object id id_offset + m.id
        self._templates = [_template(m) for m in movers]
        self.reflectivity = np.array([m.reflectivity for m in movers], dtype=np.float32)

    def __len__(self) -> int:
        return len(self.movers)

    def poses(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(M, 2) xy and (M,) heading of every mover at time ``t``."""
        if not self.movers:
            return np.zeros((0, 2)), np.zeros(0)
        if self._cache is not None and t in self._cache:
            xy, heading = self._cache[t]
            return xy[:len(self.movers)], heading[:len(self.movers)]
        states = [m.state(np.array([t])) for m in self.movers]
        return np.array([s[0][0] for s in states]), np.array([s[1][0] for s in states])

    def mesh_at(self, t: float, near_xy: np.ndarray | None = None, radius: float = np.inf):
        """World vertices (V, 3), triangles (F, 3) and per-triangle mover index at ``t``; only the
        movers within ``radius`` of ``near_xy`` when given."""
        xy, heading = self.poses(t)
        verts, tris, owner = [], [], []
        offset = 0
        for i, (m, (v, f)) in enumerate(zip(self.movers, self._templates)):
            if near_xy is not None and np.hypot(*(xy[i] - near_xy)) > radius + m.size[0]:
                continue
            c, s = np.cos(heading[i]), np.sin(heading[i])
            R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            verts.append(v @ R.T + np.array([xy[i, 0], xy[i, 1], 0.0]))
            tris.append(f + offset)
            owner.append(np.full(len(f), i, dtype=np.int32))
            offset += len(v)
        if not verts:
            return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int32)
        return np.concatenate(verts), np.concatenate(tris), np.concatenate(owner)

    def occlude(self, hits: RayHits, origins: np.ndarray, directions: np.ndarray, t: float,
                max_range: float = np.inf) -> tuple[RayHits, np.ndarray]:
        """``hits`` (the static world's) with every ray that meets a mover first replaced by that
        hit; also (N,) int32 mover index per ray (-1: static or a miss). Object ids of mover hits
        are ``id_offset + mover index``."""
        mover = np.full(len(hits.t), -1, dtype=np.int32)
        verts, tris, owner = self.mesh_at(t, origins[0, :2] if len(origins) else None, max_range)
        if len(tris) == 0:
            return hits, mover
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
        rays = np.empty((len(directions), 6), dtype=np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = directions
        out = scene.cast_rays(o3d.core.Tensor(rays))
        t_m = out["t_hit"].numpy()
        nearer = np.isfinite(t_m) & (t_m < hits.t)
        if not nearer.any():
            return hits, mover
        mover[nearer] = owner[out["primitive_ids"].numpy()[nearer]]
        t_new, obj, normal = hits.t.copy(), hits.object_id.copy(), hits.normal.copy()
        t_new[nearer] = t_m[nearer]
        obj[nearer] = self.id_offset + mover[nearer]
        normal[nearer] = out["primitive_normals"].numpy()[nearer]
        return RayHits(t=t_new, object_id=obj, normal=normal), mover

    # -- ground truth ---------------------------------------------------------------------------
    def tracks_csv(self, times: np.ndarray) -> str:
        """``timestamp,id,kind,x,y,z,yaw,length,width,height`` per scan time and mover (z: the
        base, on the ground; length along the heading)."""
        lines = ["# timestamp,id,kind,x,y,z,yaw,length,width,height"]
        for m in self.movers:
            xy, heading = m.state(times)
            L, W, H = m.size
            for t, (x, y), yaw in zip(times, xy, heading):
                yaw = float(np.arctan2(np.sin(yaw), np.cos(yaw)))
                lines.append(f"{t:.9f},{m.id},{m.kind},{x:.6f},{y:.6f},0.000000,{yaw:.6f},{L:.4f},{W:.4f},{H:.4f}")
        return "\n".join(lines) + "\n"


# -- generation -----------------------------------------------------------------------------------


def _car_loop(world: World, rng: np.random.Generator) -> np.ndarray:
    gx, gy = world.grid_x, world.grid_y
    i0, i1 = np.sort(rng.choice(len(gx), size=2, replace=False))
    j0, j1 = np.sort(rng.choice(len(gy), size=2, replace=False))
    ccw = rng.random() < 0.5
    # right-hand lane: counter-clockwise loops drive outside their rectangle, clockwise ones inside
    off = LANE_OFFSET_M if ccw else -LANE_OFFSET_M
    x0, x1, y0, y1 = gx[i0] - off, gx[i1] + off, gy[j0] - off, gy[j1] + off
    rect = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
    if not ccw:
        rect = rect[::-1]
    start = int(rng.integers(0, 4))  # which corner the path list starts at (phase does the rest)
    return np.concatenate([rect[start:-1], rect[:start + 1]])


def _sidewalk(world: World, rng: np.random.Generator) -> np.ndarray:
    layout = world.layout
    inset = layout.street_half_width - SIDEWALK_INSET_M
    side = 1.0 if rng.random() < 0.5 else -1.0
    margin = layout.corner_setback  # stay off the intersections
    if rng.random() < 0.5:  # a horizontal street y = gy[j], between gx[i] and gx[i+1]
        j = int(rng.integers(0, len(world.grid_y)))
        i = int(rng.integers(0, len(world.grid_x) - 1))
        a, b = world.grid_x[i] + margin, world.grid_x[i + 1] - margin
        y = world.grid_y[j] + side * inset
        return np.array([[a, y], [b, y]])
    i = int(rng.integers(0, len(world.grid_x)))
    j = int(rng.integers(0, len(world.grid_y) - 1))
    a, b = world.grid_y[j] + margin, world.grid_y[j + 1] - margin
    x = world.grid_x[i] + side * inset
    return np.array([[x, a], [x, b]])


def draw_pool(world: World, seed: int, sensor_xy: np.ndarray, times: np.ndarray, size: int = POOL_SIZE) -> list[Mover]:
    """``size`` candidate movers (every third a car), each clear of the robot at every scan time."""
    pool: list[Mover] = []
    for k in range(size):
        rng = np.random.default_rng([seed, MOVER_STREAM, k])
        if k % 3 == 0:
            path, loop = _car_loop(world, rng), True
            size3 = (rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.8))
            speed, refl = rng.uniform(*CAR_SPEED), rng.uniform(*CAR_REFLECTIVITY)
            kind = "car"
        else:
            path, loop = _sidewalk(world, rng), False
            d = 2.0 * rng.uniform(0.25, 0.35)
            size3 = (d, d, rng.uniform(1.6, 1.9))
            speed, refl = rng.uniform(*PEDESTRIAN_SPEED), rng.uniform(*PEDESTRIAN_REFLECTIVITY)
            kind = "pedestrian"
        length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
        if length < 1.0:
            continue
        for _ in range(PHASE_TRIES):
            m = Mover(len(pool), kind, path, loop, float(speed), float(rng.uniform(0.0, length * (1 if loop else 2))),
                      tuple(float(v) for v in size3), float(refl))
            xy, heading = m.state(times)
            if m.clearance(xy, heading, sensor_xy).min() >= ROBOT_CLEARANCE_M:
                pool.append(m)
                break
    return pool


def renumbered(movers: list[Mover]) -> list[Mover]:
    return [Mover(i, m.kind, m.path, m.loop, m.speed, m.phase, m.size, m.reflectivity) for i, m in enumerate(movers)]


def pose_cache(pool: list[Mover], times: np.ndarray) -> dict:
    """Every pool mover's pose at each of ``times``, for :class:`MoverSet` (calibration casts the
    same scans many times)."""
    states = [m.state(times) for m in pool]
    return {float(t): (np.array([s[0][k] for s in states]), np.array([s[1][k] for s in states]))
            for k, t in enumerate(times)}


def calibrate(pool: list[Mover], id_offset: int, target: float, measure, cache: dict | None = None
              ) -> tuple[MoverSet, float]:
    """The shortest prefix of ``pool`` whose ``measure(MoverSet)`` (a fraction of returns on movers)
    reaches ``target``, and that fraction. Raises ValueError when the whole pool falls short."""
    if target <= 0.0:
        return MoverSet([], id_offset), 0.0
    full = measure(MoverSet(pool, id_offset, cache))
    if full < target:
        raise ValueError(f"even {len(pool)} movers cover only {full:.3f} of the returns")
    lo, hi, f_hi = 0, len(pool), full
    while hi - lo > 1:
        mid = (lo + hi) // 2
        f = measure(MoverSet(pool[:mid], id_offset, cache))
        if f >= target:
            hi, f_hi = mid, f
        else:
            lo = mid
    return MoverSet(pool[:hi], id_offset), f_hi
