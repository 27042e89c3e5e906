"""The robot's tour: a smooth closed path through the street grid and a time law along it.

Path
    A serpentine over every intersection of the street grid (a Hamiltonian cycle of the
    ``lines x lines`` grid, so ``2 * lines`` 90-degree turns), starting and ending in the middle
    of the west street so the tour closes its own loop. Each corner is rounded by a
    curvature-continuous blend (sin^2 curvature ramps, see :func:`_corner_template`) from
    ``layout.corner_setback`` before the intersection to as far after it, so yaw rate never
    jumps. The samples (every ~1.5 m on straights, 0.2 m on blends) are interpolated by a
    periodic cubic spline ``p(u)`` (``scipy CubicSpline(bc_type='periodic')``, ``u`` = chord
    length).

Arc length
    ``S(u) = integral |p'(u)| du`` by 8-point Gauss-Legendre per spline piece; ``u(s)`` by Newton
    on it, so ``p(u(s))`` is parameterised by arc length to ~1e-12 m.

Time law ``s(t)``
    Stand still for ``stationary_s``; then a chain of segments, each either at constant speed or a
    raised-cosine speed change ``v_a -> v_b`` (acceleration ``a_max * sin``, so acceleration is
    continuous and peaks at ``A_LON_MAX``). The robot slows for each corner to
    ``min(cruise, sqrt(A_LAT_MAX / curvature))``, speeds up between corners as far as the gap
    allows, and decelerates to stop exactly back at the start.

Every derivative is analytic: spline derivatives and the chain rule through ``u(s(t))``.
Position, velocity and acceleration are those of the body (= IMU) frame origin, at a constant
height; heading is the path tangent (yaw only): body x forward, y left, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.interpolate import CubicSpline

from flockmap.simulator.world import World

A_LON_MAX = 1.5  # m/s^2, peak longitudinal acceleration of every speed change
A_LAT_MAX = 4.0  # m/s^2, lateral acceleration allowed in the corners
SAMPLE_SPACING = 1.5  # m, spacing of the samples on straights that the spline interpolates
CORNER_SPACING = 0.2  # m, spacing of the samples on corner blends (resolves their curvature)
CORNER_PAD = 1.0  # m, the corner speed holds this far before and after each corner blend
CORNER_RAMP = 0.25  # fraction of a corner blend over which its curvature rises (and falls)

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


def _cross2(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def serpentine_corners(lines: int) -> list[tuple[int, int]]:
    """Grid indices (i, j) of the tour's corners, in driving order, after the start.

    The start is the middle of street ``i = 0``, heading -y. For ``lines = 4``::

        (0,3) <------------ (1,3)...(3,3)
          |                          ^
          |     (1,2) ------------> (3,2)
          |       ^
          |     (1,1) <------------ (3,1)
          v                          ^
        (0,0) ------------------->  (3,0)
    """
    if lines < 4 or lines % 2:
        raise ValueError("the serpentine tour needs an even number of street lines >= 4")
    m = lines
    pts = [(0, 0), (m - 1, 0)]
    for j in range(1, m):
        pts += [(m - 1, j), (1, j)] if j % 2 else [(1, j), (m - 1, j)]
    pts.append((0, m - 1))
    corners = []  # drop straight-through points
    n = len(pts)
    for k in range(n):
        a, b, c = np.array(pts[k - 1]), np.array(pts[k]), np.array(pts[(k + 1) % n])
        if _cross2(b - a, c - b) != 0:
            corners.append(pts[k])
    return corners


def _corner_template(ramp: float = CORNER_RAMP, n: int = 4001) -> tuple[np.ndarray, np.ndarray]:
    """A unit left turn with continuous curvature: curvature rises as sin^2 over the first
    ``ramp`` of the turn, holds, and falls symmetrically; it turns exactly 90 degrees.

    Returns (sigma (n,), xy (n, 2)): the curve from (0, 0) heading +x to (d, d) heading +y,
    scaled so that d = 1 (the setback of both ends from the corner point (1, 0)).
    """
    sig = np.linspace(0.0, 1.0, n)
    g = np.where(sig < ramp, np.sin(0.5 * np.pi * sig / ramp) ** 2,
                 np.where(sig > 1.0 - ramp, np.sin(0.5 * np.pi * (1.0 - sig) / ramp) ** 2, 1.0))
    kappa = g * (0.5 * np.pi) / cumulative_trapezoid(g, sig)[-1]
    heading = cumulative_trapezoid(kappa, sig, initial=0.0)
    xy = np.column_stack([cumulative_trapezoid(np.cos(heading), sig, initial=0.0),
                          cumulative_trapezoid(np.sin(heading), sig, initial=0.0)])
    return sig, xy / xy[-1, 0]


def _blended_polygon(vertices: np.ndarray, setback: float, spacing: float, corner_spacing: float):
    """Samples of a closed polygon of 90-degree corners, each replaced by the curvature-continuous
    turn of :func:`_corner_template` starting ``setback`` before the corner and ending
    ``setback`` after it.

    ``vertices[0]`` must lie on a straight (it is not a corner). Returns (points (M, 2), with the
    last equal to the first; turns: list of (first, last) sample index of each corner blend).
    """
    sig, unit = _corner_template()
    unit_len = float(np.sum(np.linalg.norm(np.diff(unit, axis=0), axis=1)))
    n = len(vertices)
    pts: list[np.ndarray] = [vertices[0]]
    turns = []
    cursor = vertices[0]
    for k in range(1, n + 1):
        c = vertices[k % n]
        if k == n:  # back to the start: a straight into it
            seg_end, corner = c, None
        else:
            d_in = c - vertices[k - 1]
            d_out = vertices[(k + 1) % n] - c
            d_in, d_out = d_in / np.linalg.norm(d_in), d_out / np.linalg.norm(d_out)
            if abs(np.dot(d_in, d_out)) > 1e-9:
                raise ValueError("the tour's corners must be 90-degree turns")
            seg_end = c - setback * d_in
            corner = (c, d_in, d_out)
            if np.dot(seg_end - cursor, d_in) < 0.5:
                raise ValueError("a street segment is too short for the corner setback")
        length = np.linalg.norm(seg_end - cursor)
        steps = max(1, int(np.ceil(length / spacing)))
        for f in np.arange(1, steps + 1) / steps:
            pts.append(cursor + f * (seg_end - cursor))
        if corner is not None:
            c, d_in, d_out = corner
            steps = max(3, int(np.ceil(unit_len * setback / corner_spacing)))
            fs = np.linspace(0.0, 1.0, steps + 1)[1:]
            local = np.column_stack([np.interp(fs, sig, unit[:, 0]), np.interp(fs, sig, unit[:, 1])])
            first = len(pts) - 1
            for x, y in setback * local:  # the template turns left: y is along d_out
                pts.append(seg_end + x * d_in + y * d_out)
            turns.append((first, len(pts) - 1))
            cursor = c + setback * d_out
    out = np.array(pts)
    out[-1] = out[0]
    return out, turns


class ArcLengthPath:
    """A closed planar C2 curve ``p(s)``, ``s`` in [0, length], with analytic derivatives."""

    def __init__(self, points: np.ndarray) -> None:
        chord = np.linalg.norm(np.diff(points, axis=0), axis=1)
        self.knots = np.concatenate([[0.0], np.cumsum(chord)])
        self.spline = CubicSpline(self.knots, points, bc_type="periodic", axis=0)
        self._d1 = self.spline.derivative(1)
        self._d2 = self.spline.derivative(2)
        pieces = self._integrate(self.knots[:-1], self.knots[1:])
        self.s_knots = np.concatenate([[0.0], np.cumsum(pieces)])
        self.length = float(self.s_knots[-1])

    def _speed(self, u: np.ndarray) -> np.ndarray:
        return np.linalg.norm(self._d1(u), axis=-1)

    def _integrate(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        mid, half = 0.5 * (a + b), 0.5 * (b - a)
        nodes = mid[:, None] + half[:, None] * _GL_X[None, :]
        return half * (self._speed(nodes.ravel()).reshape(nodes.shape) @ _GL_W)

    def arc_length(self, u: np.ndarray) -> np.ndarray:
        """``S(u)``: arc length from u = 0 (u within [0, knots[-1]])."""
        u = np.asarray(u, dtype=np.float64)
        i = np.clip(np.searchsorted(self.knots, u, side="right") - 1, 0, len(self.knots) - 2)
        return self.s_knots[i] + self._integrate(self.knots[i], u)

    def u_of_s(self, s: np.ndarray) -> np.ndarray:
        """Spline parameter at arc length ``s`` (Newton on ``S(u) = s``, converged to ~1e-12)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        u = np.interp(s, self.s_knots, self.knots)
        for _ in range(6):
            u = u - (self.arc_length(u) - s) / self._speed(u)
            u = np.clip(u, 0.0, self.knots[-1])
        return u

    def derivatives(self, u: np.ndarray):
        return self.spline(u), self._d1(u), self._d2(u)

    def curvature(self, s: np.ndarray) -> np.ndarray:
        _, d1, d2 = self.derivatives(self.u_of_s(s))
        return (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3


class TimeLaw:
    """``s(t)`` as a chain of constant-speed and raised-cosine speed-change segments.

    In a segment of duration ``T`` from speed ``va`` to ``vb`` (``dv = vb - va``; 0 for constant):
    ``v = va + dv/2 (1 - cos(pi tau/T))``, ``a = dv pi/(2T) sin(pi tau/T)``,
    ``s = s0 + va tau + dv/2 (tau - T/pi sin(pi tau/T))``.
    Before the first segment the robot is at s = 0, after the last at s = length, at rest.
    """

    def __init__(self, t0, T, s0, va, vb, length: float) -> None:
        self.t0, self.T, self.s0 = np.asarray(t0), np.asarray(T), np.asarray(s0)
        self.va, self.vb = np.asarray(va), np.asarray(vb)
        self.length = float(length)
        self.t_start = float(self.t0[0])
        self.t_end = float(self.t0[-1] + self.T[-1])
        self.t_ramp_end = float(self.t0[0] + self.T[0])  # end of the first speed-up
        self.t_decel_start = float(self.t0[-1])  # start of the final slow-down to rest

    def __call__(self, t: np.ndarray):
        """(s, ds/dt, d2s/dt2) at times ``t``."""
        t = np.asarray(t, dtype=np.float64)
        i = np.clip(np.searchsorted(self.t0, t, side="right") - 1, 0, len(self.t0) - 1)
        T, va, dv = self.T[i], self.va[i], self.vb[i] - self.va[i]
        tau = np.clip(t - self.t0[i], 0.0, T)
        ph = np.pi * tau / T
        s = self.s0[i] + va * tau + 0.5 * dv * (tau - T / np.pi * np.sin(ph))
        v = va + 0.5 * dv * (1.0 - np.cos(ph))
        a = dv * np.pi / (2.0 * T) * np.sin(ph)
        before, after = t < self.t_start, t > self.t_end
        s = np.where(before, 0.0, np.where(after, self.length, s))
        v = np.where(before | after, 0.0, v)
        a = np.where(before | after, 0.0, a)
        return s, v, a


def _change_distance(v1: float, v2: float) -> float:
    """Distance a raised-cosine speed change v1 -> v2 at peak acceleration A_LON_MAX takes."""
    return np.pi * abs(v2 * v2 - v1 * v1) / (4.0 * A_LON_MAX)


def build_time_law(holds: list[tuple[float, float, float]], length: float, cruise: float,
                   t_start: float) -> TimeLaw:
    """Time law through speed holds ``(s_begin, s_end, v)`` (corners), from rest at s = 0 to rest
    at s = ``length``, never faster than ``cruise``."""
    holds = [(0.0, 0.0, 0.0)] + sorted(holds) + [(length, length, 0.0)]
    v = [h[2] for h in holds]
    for _ in range(2):  # forward/backward: every hold speed reachable from its neighbours
        for k in range(1, len(holds)):
            g = holds[k][0] - holds[k - 1][1]
            v[k] = min(v[k], np.sqrt(v[k - 1] ** 2 + 4.0 * A_LON_MAX * max(g, 0.0) / np.pi))
        for k in range(len(holds) - 2, -1, -1):
            g = holds[k + 1][0] - holds[k][1]
            v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 4.0 * A_LON_MAX * max(g, 0.0) / np.pi))
    segs: list[tuple[float, float, float]] = []  # (distance, va, vb)
    for k in range(len(holds) - 1):
        if k > 0 and holds[k][1] > holds[k][0]:
            segs.append((holds[k][1] - holds[k][0], v[k], v[k]))
        g = holds[k + 1][0] - holds[k][1]
        vin, vout = v[k], v[k + 1]
        vp = min(cruise, np.sqrt(0.5 * (vin**2 + vout**2) + 2.0 * A_LON_MAX * g / np.pi))
        vp = max(vp, vin, vout)
        d1, d2 = _change_distance(vin, vp), _change_distance(vp, vout)
        segs += [(d1, vin, vp), (max(g - d1 - d2, 0.0), vp, vp), (d2, vp, vout)]
    t0, T, s0, va, vb = [], [], [], [], []
    t, s = t_start, 0.0
    for dist, a, b in segs:
        if dist <= 1e-9:
            continue
        dur = dist / b if a == b else np.pi * abs(b - a) / (2.0 * A_LON_MAX)
        t0.append(t), T.append(dur), s0.append(s), va.append(a), vb.append(b)
        t, s = t + dur, s + dur * (a + b) / 2.0
    return TimeLaw(t0, T, s0, va, vb, length)


@dataclass(frozen=True)
class MotionState:
    """Body (= IMU) frame states at N times, world frame, from analytic derivatives: what the IMU
    model reads. Subclasses provide ``R_world_body`` (N,3,3) and ``angular_velocity_body`` (N,3)."""

    t: np.ndarray  # (N,)
    position: np.ndarray  # (N, 3) m
    velocity: np.ndarray  # (N, 3) m/s
    acceleration: np.ndarray  # (N, 3) m/s^2

    @property
    def T_world_body(self) -> np.ndarray:
        T = np.tile(np.eye(4), (len(self.t), 1, 1))
        T[:, :3, :3] = self.R_world_body
        T[:, :3, 3] = self.position
        return T


@dataclass(frozen=True)
class TrajectoryState(MotionState):
    """The tour's states: yaw only (flat ground)."""

    yaw: np.ndarray  # (N,) rad
    yaw_rate: np.ndarray  # (N,) rad/s, also the body z angular velocity (flat ground)
    speed_along: np.ndarray  # (N,) m/s, ds/dt

    @property
    def R_world_body(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        R = np.zeros((len(self.t), 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
        return R

    @property
    def angular_velocity_body(self) -> np.ndarray:
        """(N, 3) rad/s in the body frame."""
        w = np.zeros((len(self.t), 3))
        w[:, 2] = self.yaw_rate
        return w


class Trajectory:
    """The tour of one world: ``state(t)`` for any times, analytic derivatives throughout.

    ``laps`` > 1 drives the closed tour that many times without stopping: the time law runs over
    ``laps * length`` (every lap's corner holds repeated), and the path is read at the arc length
    modulo one lap (the spline is periodic, so the start straight joins the end smoothly).
    ``length`` stays one lap's; ``driven_length`` is all of them."""

    def __init__(self, world: World, cruise_speed: float, stationary_s: float, body_height: float,
                 laps: int = 1) -> None:
        layout = world.layout
        corners = [world.intersection(i, j) for i, j in serpentine_corners(layout.lines)]
        start = np.array([world.grid_x[0], 0.5 * (world.grid_y[0] + world.grid_y[-1])])
        vertices = np.array([start] + corners)
        points, turns = _blended_polygon(vertices, layout.corner_setback, SAMPLE_SPACING, CORNER_SPACING)
        self.path = ArcLengthPath(points)
        self.length = self.path.length
        self.body_height = float(body_height)
        self.cruise_speed = float(cruise_speed)
        self.num_corners = len(turns)
        holds = []
        probe = np.linspace(0.0, 1.0, 41)
        for first, last in turns:
            s_a, s_b = self.path.arc_length(self.path.knots[[first, last]])
            s_a, s_b = max(s_a - CORNER_PAD, 0.0), min(s_b + CORNER_PAD, self.length)
            kappa = np.max(np.abs(self.path.curvature(s_a + probe * (s_b - s_a))))
            holds.append((s_a, s_b, min(cruise_speed, np.sqrt(A_LAT_MAX / kappa))))
        self.laps = int(laps)
        if self.laps < 1:
            raise ValueError(f"laps must be >= 1, got {laps}")
        self.driven_length = self.laps * self.length
        holds = [(a + k * self.length, b + k * self.length, v) for k in range(self.laps) for a, b, v in holds]
        self.law = build_time_law(holds, self.driven_length, cruise_speed, stationary_s)
        self.duration = self.law.t_end

    def state(self, t: np.ndarray) -> TrajectoryState:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s, sd, sdd = self.law(t)
        if self.laps > 1:  # the lap's own arc length (the end of the last lap is the start point)
            s = np.where(s >= self.driven_length, self.length, np.mod(s, self.length))
        u = self.path.u_of_s(s)
        p, d1, d2 = self.path.derivatives(u)
        n1 = np.linalg.norm(d1, axis=1)
        ud = sd / n1
        udd = sdd / n1 - sd * np.einsum("ij,ij->i", d1, d2) / n1**3 * ud
        n = len(t)
        pos = np.column_stack([p, np.full(n, self.body_height)])
        vel = np.column_stack([d1 * ud[:, None], np.zeros(n)])
        acc = np.column_stack([d2 * (ud**2)[:, None] + d1 * udd[:, None], np.zeros(n)])
        yaw = np.arctan2(d1[:, 1], d1[:, 0])
        yaw_rate = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / n1**2 * ud
        return TrajectoryState(t, pos, vel, acc, yaw, yaw_rate, sd)

    def T_world_body(self, t: np.ndarray) -> np.ndarray:
        return self.state(t).T_world_body

    def path_xy(self, spacing: float = 0.1) -> np.ndarray:
        """Dense samples (M, 2) of the driven path, for clearance checks and plots."""
        s = np.linspace(0.0, self.length, max(2, int(np.ceil(self.length / spacing)) + 1))
        return self.path.spline(self.path.u_of_s(s))


def default_speed(size: int) -> float:
    """Cruise speed (m/s) when the config leaves it null: 5, 7, 9 for 50, 100, 150 m."""
    return {50: 5.0, 100: 7.0, 150: 9.0}[int(size)]


