"""Analytic, C2-smooth body trajectories for the simulator (world frame z up, body = IMU frame,
body x forward, y left, z up).

Every route is evaluated in closed form at any array of true times (seconds since the start
of the sequence): position, velocity and acceleration in the world frame, the rotation
world-from-body and the body angular rate. Nothing here is integrated numerically, so the
IMU, the camera and the ground truth are exact readings of one motion. This module knows
nothing about sensors, noise, files or timing effects.

Orientation is R_wb = Rz(yaw) Ry(pitch) Rx(roll); the body rate follows from the Euler
angles and their analytic time derivatives (see ``euler_body_rate``).

Routes (``speed`` in m/s, ``still_start_s`` fully still at the start, then a quintic
smoothstep ramp to speed over ``RAMP_S``):
  slalom            ground robot weaving (yaw-heavy), mean forward speed = speed
  figure8           3-D figure eight (lemniscate) with rotation about all axes, mean speed
  shake             hand-held shaking 1-10 Hz in a room; ``speed`` scales the vigour
                    (2.0 = rotation rates of ~2-4 rad/s peak, a few cm of translation)
  corridor          straight line at constant speed, no rotation at all (td unobservable)
  drive_park_drive  gentle weave, park fully still (~20 s; >= 5 s for short sequences),
                    drive again
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vio.errors import VioError

G_W = np.array([0.0, 0.0, -9.81])   # gravity in the world frame, m/s^2
RAMP_S = 2.0                        # duration of every speed ramp (quintic smoothstep), s
ROUTES = ("slalom", "figure8", "shake", "corridor", "drive_park_drive")


# ---------------------------------------------------------------- smooth ramps
def smoothstep(x: np.ndarray):
    """Quintic smoothstep S(x) = 6x^5 - 15x^4 + 10x^3 on [0, 1] (0 below, 1 above) with its
    first and second derivatives and its integral from 0 (C2 at both ends)."""
    x = np.asarray(x, float)
    xc = np.clip(x, 0.0, 1.0)
    S = xc ** 3 * (10.0 - 15.0 * xc + 6.0 * xc ** 2)
    inside = (x > 0.0) & (x < 1.0)
    S1 = np.where(inside, 30.0 * xc ** 2 * (1.0 - xc) ** 2, 0.0)
    S2 = np.where(inside, 60.0 * xc * (1.0 - xc) * (1.0 - 2.0 * xc), 0.0)
    Si = np.where(x <= 1.0, xc ** 6 - 3.0 * xc ** 5 + 2.5 * xc ** 4, 0.5 + (x - 1.0))
    return S, S1, S2, Si


@dataclass
class Progress:
    """Distance along a path s(t) whose rate is ``speed`` times a sum of signed smoothstep
    ramps: sdot(t) = speed * sum_j sign_j * S((t - start_j) / RAMP_S)."""
    speed: float
    ramps: tuple  # ((start_s, sign), ...)

    def __call__(self, t: np.ndarray):
        t = np.asarray(t, float)
        s = np.zeros_like(t)
        s1 = np.zeros_like(t)
        s2 = np.zeros_like(t)
        for start, sign in self.ramps:
            S, S1, S2, Si = smoothstep((t - start) / RAMP_S)
            s += sign * RAMP_S * Si
            s1 += sign * S
            s2 += sign * S1 / RAMP_S
        return self.speed * s, self.speed * s1, self.speed * s2


# ---------------------------------------------------------------- rotations
def euler_to_R(ang: np.ndarray) -> np.ndarray:
    """(N,3) roll, pitch, yaw -> (N,3,3) R = Rz(yaw) Ry(pitch) Rx(roll) (world from body)."""
    r, p, y = ang[:, 0], ang[:, 1], ang[:, 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty((ang.shape[0], 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def euler_body_rate(ang: np.ndarray, ang_dot: np.ndarray) -> np.ndarray:
    """Body angular rate of R = Rz(yaw) Ry(pitch) Rx(roll) (R^T dR/dt = [w]x):
    w = [roll' - sin(p) yaw',  cos(r) pitch' + sin(r) cos(p) yaw',  -sin(r) pitch' + cos(r) cos(p) yaw']."""
    r, p = ang[:, 0], ang[:, 1]
    dr, dp, dy = ang_dot[:, 0], ang_dot[:, 1], ang_dot[:, 2]
    return np.stack([dr - np.sin(p) * dy,
                     np.cos(r) * dp + np.sin(r) * np.cos(p) * dy,
                     -np.sin(r) * dp + np.cos(r) * np.cos(p) * dy], axis=1)


@dataclass
class State:
    """The true motion at an array of times (all world frame except ``omega_b``)."""
    t: np.ndarray        # (N,) s since the sequence start
    p: np.ndarray        # (N,3) m
    v: np.ndarray        # (N,3) m/s
    a: np.ndarray        # (N,3) m/s^2
    R: np.ndarray        # (N,3,3) world from body
    omega_b: np.ndarray  # (N,3) rad/s, body frame


# ---------------------------------------------------------------- routes
class Route:
    """Base: subclasses implement ``_eval(t) -> (p, v, a, ang, ang_dot)``."""
    name = "route"
    kind = "ground"   # ground | hall | room: which world (landmark layout) suits it

    def __init__(self, speed: float, duration: float, still_start_s: float):
        if not np.isfinite(speed) or speed <= 0:
            raise VioError(f"speed must be a positive number of m/s, got {speed}")
        if not np.isfinite(duration) or duration <= 0:
            raise VioError(f"duration must be positive seconds, got {duration}")
        if still_start_s < 0:
            raise VioError(f"still_start_s must be >= 0, got {still_start_s}")
        self.speed = float(speed)
        self.duration = float(duration)
        self.still_start_s = float(still_start_s)
        # with no still start the body is already at speed at t = 0 (the ramp lies before 0)
        self.ramp_start_s = self.still_start_s if self.still_start_s > 0 else -RAMP_S

    def __call__(self, t) -> State:
        t = np.atleast_1d(np.asarray(t, float))
        p, v, a, ang, ang_dot = self._eval(t)
        return State(t, p, v, a, euler_to_R(ang), euler_body_rate(ang, ang_dot))

    def path_samples(self, step_m: float = 0.5, extend_m: float = 0.0) -> np.ndarray:
        """Positions along the whole route (for placing landmarks), (N,3)."""
        t = np.linspace(0.0, self.duration, max(2, int(self.duration * 50) + 1))
        return self(t).p

    # progress with a still start then a ramp to speed (the ramp starts when stillness ends)
    def _start_ramp(self):
        return ((self.ramp_start_s, +1.0),)


class PathRoute(Route):
    """A route that follows a planar/3-D path parameterised by distance-like progress s; the
    orientation is a function of s only, so the body is exactly still whenever sdot = 0."""

    path_scale = 1.0   # progress-to-parameter scale (set so the mean speed equals ``speed``)

    def __init__(self, speed, duration, still_start_s):
        super().__init__(speed, duration, still_start_s)
        self.progress = Progress(self.speed, self._ramps())
        # normalise: mean |dP/ds| over one nominal period is 1 (so mean speed = speed)
        s = np.linspace(0.0, self._period_m(), 4001)[:-1]
        _, P1, _ = self._path(s)
        self.path_scale = 1.0 / float(np.mean(np.linalg.norm(P1, axis=1)))

    def _ramps(self):
        return self._start_ramp()

    def _period_m(self) -> float:
        return 10.0

    def _path(self, s):          # -> P, P_s, P_ss (N,3)
        raise NotImplementedError

    def _angles(self, s, P1, P2):  # -> ang, ang_s (N,3) roll, pitch, yaw
        raise NotImplementedError

    def _eval(self, t):
        s, s1, s2 = self.progress(t)
        k = self.path_scale
        u = k * s
        P, P1, P2 = self._path(u)
        p = P
        v = P1 * (k * s1)[:, None]
        a = P2 * ((k * s1) ** 2)[:, None] + P1 * (k * s2)[:, None]
        ang, ang_u = self._angles(u, P1, P2)
        ang_dot = ang_u * (k * s1)[:, None]
        return p, v, a, ang, ang_dot

    def path_samples(self, step_m: float = 0.5, extend_m: float = 0.0) -> np.ndarray:
        s_end, _, _ = self.progress(np.array([self.duration]))
        u = np.arange(-extend_m, s_end[0] * self.path_scale + extend_m + step_m, step_m)
        return self._path(u)[0]


def _heading(P1, P2):
    """Yaw of the path tangent and its derivative along the path."""
    x1, y1, x2, y2 = P1[:, 0], P1[:, 1], P2[:, 0], P2[:, 1]
    yaw = np.arctan2(y1, x1)
    yaw_s = (x1 * y2 - y1 * x2) / (x1 ** 2 + y1 ** 2)
    return yaw, yaw_s


class Weave(PathRoute):
    """Ground path x = s, y = A sin(2 pi s / L); heading along the tangent (non-holonomic)."""
    height = 0.70       # body (IMU) height above the floor, m (a delivery robot)
    amplitude = 1.2     # lateral weave amplitude, m
    wavelength = 10.0   # m

    def _period_m(self):
        return self.wavelength

    def _path(self, s):
        w = 2.0 * np.pi / self.wavelength
        A = self.amplitude
        z = np.zeros_like(s)
        P = np.stack([s, A * np.sin(w * s), z + self.height], axis=1)
        P1 = np.stack([np.ones_like(s), A * w * np.cos(w * s), z], axis=1)
        P2 = np.stack([z, -A * w * w * np.sin(w * s), z], axis=1)
        return P, P1, P2

    def _angles(self, s, P1, P2):
        yaw, yaw_s = _heading(P1, P2)
        z = np.zeros_like(yaw)
        return np.stack([z, z, yaw], axis=1), np.stack([z, z, yaw_s], axis=1)


class Slalom(Weave):
    """Cones 6 m apart: peak lateral acceleration 0.33 g and yaw rate 0.9 rad/s at 3.4 m/s
    (0.7 g, 1.3 rad/s at 5 m/s) - hard driving for a delivery robot: yaw-heavy, so the
    angular acceleration makes td observable within a half-second window."""
    name = "slalom"
    amplitude = 1.0
    wavelength = 12.0


class Corridor(Weave):
    name = "corridor"
    amplitude = 0.0


class DriveParkDrive(Weave):
    """Drives the slalom, parks (fully still), drives on: td is excited while driving and
    must be held - not re-estimated from nothing - while parked."""
    name = "drive_park_drive"
    amplitude = 1.0
    wavelength = 12.0
    PARK_S = 20.0       # park length for long sequences, s
    MIN_PARK_S = 5.0

    def __init__(self, speed, duration, still_start_s):
        moving = duration - still_start_s
        self.park_s = float(min(self.PARK_S, 0.5 * moving))
        if self.park_s < self.MIN_PARK_S or (moving - self.park_s) < 4.0 * RAMP_S:
            # the park is half the moving time (up to PARK_S): both halves must hold MIN_PARK_S
            # and the two drives their four ramps
            need = still_start_s + max(2.0 * self.MIN_PARK_S, 8.0 * RAMP_S)
            raise VioError(f"drive_park_drive needs duration >= {need:.0f} s "
                           f"(still start + two drives with ramps + a >= 5 s park); got {duration} s")
        half = 0.5 * (moving - self.park_s)
        t1 = still_start_s if still_start_s > 0 else -RAMP_S
        self.park_start_s = t1 + half          # fully still from here ...
        self.park_end_s = self.park_start_s + self.park_s   # ... to here
        self._ramp_list = ((t1, +1.0), (self.park_start_s - RAMP_S, -1.0), (self.park_end_s, +1.0))
        super().__init__(speed, duration, still_start_s)

    def _ramps(self):
        return self._ramp_list


class Figure8(PathRoute):
    """Lemniscate of Gerono x = a sin u, y = b sin u cos u, z = h + c cos u, heading along
    the tangent plus wobble, pitch and roll oscillating: rotation about all three axes."""
    name = "figure8"
    kind = "hall"
    a, b, c, height = 6.0, 5.0, 0.5, 1.5

    def _period_m(self):
        return 2.0 * np.pi

    def _path(self, u):
        a, b, c = self.a, self.b, self.c
        su, cu, s2, c2 = np.sin(u), np.cos(u), np.sin(2 * u), np.cos(2 * u)
        P = np.stack([a * su, 0.5 * b * s2, self.height + c * cu], axis=1)
        P1 = np.stack([a * cu, b * c2, -c * su], axis=1)
        P2 = np.stack([-a * su, -2.0 * b * s2, -c * cu], axis=1)
        return P, P1, P2

    def _angles(self, u, P1, P2):
        yaw0, yaw0_u = _heading(P1, P2)
        yaw = yaw0 + 0.20 * np.sin(3 * u + 0.3)
        yaw_u = yaw0_u + 0.60 * np.cos(3 * u + 0.3)
        pitch = 0.25 * np.sin(2 * u + 1.0) + 0.08 * np.sin(5 * u)
        pitch_u = 0.50 * np.cos(2 * u + 1.0) + 0.40 * np.cos(5 * u)
        roll = 0.35 * np.sin(u + 0.5) + 0.10 * np.sin(4 * u + 2.0)
        roll_u = 0.35 * np.cos(u + 0.5) + 0.40 * np.cos(4 * u + 2.0)
        return (np.stack([roll, pitch, yaw], axis=1),
                np.stack([roll_u, pitch_u, yaw_u], axis=1))

    def path_samples(self, step_m: float = 0.5, extend_m: float = 0.0) -> np.ndarray:
        u = np.linspace(0, 2 * np.pi, 400)   # the whole closed curve
        return self._path(u)[0]


class Shake(Route):
    """Hand-held shaking at 1-10 Hz about a fixed point in a room, facing +x. The shake fades
    in with the smoothstep ramp after the still start. Sums of sines, so exact derivatives."""
    name = "shake"
    kind = "room"
    centre = np.array([0.0, 0.0, 1.4])
    # (amplitude, frequency Hz, phase) per axis; rates at speed=2: peak ~2-4 rad/s
    ROT = {0: ((0.090, 1.7, 0.0), (0.030, 5.3, 1.0), (0.009, 9.1, 2.0)),    # roll
           1: ((0.120, 1.3, 0.5), (0.038, 4.1, 2.5), (0.010, 8.3, 0.7)),    # pitch
           2: ((0.150, 1.1, 1.5), (0.045, 3.7, 0.2), (0.012, 7.7, 1.9))}    # yaw
    TRANS = {0: ((0.020, 1.2, 0.3), (0.006, 4.7, 1.1)),
             1: ((0.025, 1.5, 2.0), (0.006, 3.9, 0.4)),
             2: ((0.015, 2.1, 1.2), (0.005, 6.1, 2.2))}

    def __init__(self, speed, duration, still_start_s):
        super().__init__(speed, duration, still_start_s)
        self.vigour = self.speed / 2.0

    def _gate(self, t):
        S, S1, S2, _ = smoothstep((t - self.ramp_start_s) / RAMP_S)
        return S, S1 / RAMP_S, S2 / RAMP_S ** 2

    @staticmethod
    def _sines(t, terms, scale):
        f = np.zeros_like(t)
        f1 = np.zeros_like(t)
        f2 = np.zeros_like(t)
        for A, hz, ph in terms:
            w = 2 * np.pi * hz
            f += scale * A * np.sin(w * t + ph)
            f1 += scale * A * w * np.cos(w * t + ph)
            f2 -= scale * A * w * w * np.sin(w * t + ph)
        return f, f1, f2

    def _eval(self, t):
        g, g1, g2 = self._gate(t)
        n = t.shape[0]
        p = np.tile(self.centre, (n, 1))
        v = np.zeros((n, 3))
        a = np.zeros((n, 3))
        ang = np.zeros((n, 3))
        ang_dot = np.zeros((n, 3))
        for i in range(3):
            f, f1, f2 = self._sines(t, self.TRANS[i], self.vigour)
            p[:, i] += g * f
            v[:, i] = g1 * f + g * f1
            a[:, i] = g2 * f + 2 * g1 * f1 + g * f2
            f, f1, _ = self._sines(t, self.ROT[i], self.vigour)
            ang[:, i] = g * f
            ang_dot[:, i] = g1 * f + g * f1
        return p, v, a, ang, ang_dot

    def path_samples(self, step_m: float = 0.5, extend_m: float = 0.0) -> np.ndarray:
        return self.centre[None, :].copy()


_CLASSES = {"slalom": Slalom, "figure8": Figure8, "shake": Shake, "corridor": Corridor,
            "drive_park_drive": DriveParkDrive}


def make_route(name: str, speed: float, duration: float, still_start_s: float = 1.0) -> Route:
    try:
        cls = _CLASSES[name]
    except KeyError:
        raise VioError(f"unknown route {name!r}; choose one of {', '.join(ROUTES)}") from None
    return cls(speed, duration, still_start_s)
