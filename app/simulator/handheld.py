"""A handheld camera's path: one smooth closed loop around the middle of the room, looking outward.

Everything is a function of a loop phase ``phi`` in [0, 2 pi] (Fourier series, so every
derivative is analytic), and ``phi(t) = 2 pi s(t) / L`` follows the LiDAR tour's time law
(:func:`flockmap.simulator.trajectory.build_time_law`): at rest for ``stationary_s`` (the EKF aligns
gravity from it), a raised-cosine speed-up to the nominal speed, a raised-cosine stop exactly
back at the start. ``L`` is the loop's length, so the nominal speed is the mean speed along the
loop; the actual speed varies with the loop's shape (about +-25%).

The loop is an ellipse of 2.0 x 1.2 m semi-axes at 1.35 m height with small harmonic wobbles in
position, heading, pitch and roll. The body (= IMU) frame is x forward, y left, z up; its
orientation is ``Rz(yaw) Ry(pitch) Rx(roll)`` with the yaw turning once around (the camera looks
out at the walls, the furniture and the floor, 1-3 m away), a pitch of about 17 degrees down, and a few degrees
of roll. Returning to ``phi = 2 pi`` returns to the starting pose exactly: a loop closure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockmap.simulator.trajectory import MotionState, build_time_law
from flockmap.geometry import se3


@dataclass(frozen=True)
class Fourier:
    """``c0 + c1 phi + sum_k a_k sin(n_k phi + p_k)`` and its first two derivatives in phi."""

    c0: float
    c1: float
    terms: tuple[tuple[int, float, float], ...]  # (n, amplitude, phase)

    def __call__(self, phi: np.ndarray, order: int = 0) -> np.ndarray:
        """The ``order``-th derivative (0, 1 or 2) at ``phi``."""
        out = (self.c0 + self.c1 * phi, np.full_like(phi, self.c1), np.zeros_like(phi))[order]
        for n, a, p in self.terms:
            arg = n * phi + p
            out = out + a * n**order * (np.sin(arg), np.cos(arg), -np.sin(arg))[order]
        return out


# The loop: x = 2.0 cos(phi) + ..., y = 1.2 sin(phi) + ... (cos as sin(. + pi/2)).
_HALF_PI = 0.5 * np.pi
X = Fourier(0.0, 0.0, ((1, 2.0, _HALF_PI), (3, 0.08, 0.7)))
Y = Fourier(0.0, 0.0, ((1, 1.2, 0.0), (2, 0.06, _HALF_PI)))
Z = Fourier(1.35, 0.0, ((2, 0.08, 0.4), (5, 0.03, 1.1)))
YAW = Fourier(0.0, 1.0, ((2, 0.3, 0.3), (5, 0.08, 2.0)))
PITCH = Fourier(0.3, 0.0, ((3, 0.08, 1.0), (7, 0.02, 0.2)))
ROLL = Fourier(0.0, 0.0, ((4, 0.04, 0.5), (9, 0.01, 1.3)))

_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)


@dataclass(frozen=True)
class RigidState(MotionState):
    """The loop's states: full 3-D orientation."""

    R_world_body: np.ndarray  # (N, 3, 3)
    angular_velocity_body: np.ndarray  # (N, 3) rad/s, body frame


def _loop_length() -> float:
    edges = np.linspace(0.0, 2.0 * np.pi, 65)
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * np.diff(edges)
    phi = (mid[:, None] + half[:, None] * _GL_X[None, :]).ravel()
    speed = np.sqrt(X(phi, 1) ** 2 + Y(phi, 1) ** 2 + Z(phi, 1) ** 2).reshape(len(mid), -1)
    return float(np.sum(half * (speed @ _GL_W)))


class HandheldLoop:
    """``state(t)`` of the handheld loop at any times; rest before the start and after the end."""

    def __init__(self, speed_m_s: float, stationary_s: float) -> None:
        self.length = _loop_length()
        self.cruise_speed = float(speed_m_s)
        self.law = build_time_law([], self.length, self.cruise_speed, stationary_s)
        self.duration = self.law.t_end

    def phase(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(phi, dphi/dt, d2phi/dt2) at times ``t``."""
        s, sd, sdd = self.law(t)
        k = 2.0 * np.pi / self.length
        return k * s, k * sd, k * sdd

    def state(self, t: np.ndarray) -> RigidState:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        phi, w, wd = self.phase(t)
        axes = (X, Y, Z)
        pos = np.column_stack([f(phi) for f in axes])
        d1 = np.column_stack([f(phi, 1) for f in axes])
        d2 = np.column_stack([f(phi, 2) for f in axes])
        yaw, pitch, roll = YAW(phi), PITCH(phi), ROLL(phi)
        omega = se3.zyx_body_rates(pitch, roll, YAW(phi, 1) * w, PITCH(phi, 1) * w, ROLL(phi, 1) * w)
        return RigidState(
            t=t, position=pos, velocity=d1 * w[:, None],
            acceleration=d2 * (w**2)[:, None] + d1 * wd[:, None],
            R_world_body=se3.rotation_zyx(yaw, pitch, roll), angular_velocity_body=omega,
        )

    def T_world_body(self, t: np.ndarray) -> np.ndarray:
        return self.state(t).T_world_body
