"""Static landmarks (world points) on structures around a route: walls, floor, pillars and
boxes 2-15 m from the path, dense enough that ~150-300 are in view of the camera.

Three layouts, chosen by the route's ``kind``: ``ground`` (a street/corridor: two walls along
the weave, floor, pillars, an end wall), ``hall`` (a closed hall around the figure eight, with
pillars), ``room`` (a room around the hand-held shake, with boxes). Points closer than
``MIN_DIST_M`` to the path are removed. Every landmark also gets a stable appearance
(blob size factor, contrast sign/strength) and a stable random tracker priority.
This module does not project or observe anything.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

MIN_DIST_M = 2.0


@dataclass
class World:
    points: np.ndarray      # (L,3) world, m
    priority: np.ndarray    # (L,) float in [0,1): lower = picked first by the tracker
    contrast: np.ndarray    # (L,) signed blob amplitude, grey levels per unit brightness
    size: np.ndarray        # (L,) blob radius factor (m-scale of the printed blob)

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _rect(rng, origin, e1, e2, density):
    """Uniform random points on the parallelogram origin + a e1 + b e2, a, b in [0, 1]."""
    area = float(np.linalg.norm(np.cross(e1, e2)))
    n = rng.poisson(area * density)
    ab = rng.random((n, 2))
    return np.asarray(origin) + ab[:, :1] * np.asarray(e1) + ab[:, 1:] * np.asarray(e2)


def _box(rng, lo, hi, density, faces=("x-", "x+", "y-", "y+", "z+")):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d = hi - lo
    ex, ey, ez = np.array([d[0], 0, 0]), np.array([0, d[1], 0]), np.array([0, 0, d[2]])
    out = []
    if "x-" in faces:
        out.append(_rect(rng, lo, ey, ez, density))
    if "x+" in faces:
        out.append(_rect(rng, lo + ex, ey, ez, density))
    if "y-" in faces:
        out.append(_rect(rng, lo, ex, ez, density))
    if "y+" in faces:
        out.append(_rect(rng, lo + ey, ex, ez, density))
    if "z-" in faces:
        out.append(_rect(rng, lo, ex, ey, density))
    if "z+" in faces:
        out.append(_rect(rng, lo + ez, ex, ey, density))
    return np.concatenate(out) if out else np.zeros((0, 3))


def _pillar(rng, centre_xy, radius, height, density):
    n = rng.poisson(2 * np.pi * radius * height * density)
    th = rng.random(n) * 2 * np.pi
    z = rng.random(n) * height
    return np.stack([centre_xy[0] + radius * np.cos(th), centre_xy[1] + radius * np.sin(th), z], 1)


def _ground(rng, path, route, dens):
    half = getattr(route, "amplitude", 0.0) + 3.0 + 0.5   # wall distance from the centre line
    x0, x1 = float(path[:, 0].min()) - 6.0, float(path[:, 0].max()) + 16.0
    L = x1 - x0
    pts = [
        _rect(rng, (x0, -half, 0.0), (L, 0, 0), (0, 0, 3.5), 1.3 * dens),   # right wall
        _rect(rng, (x0, +half, 0.0), (L, 0, 0), (0, 0, 3.5), 1.3 * dens),   # left wall
        _rect(rng, (x0, -half, 0.0), (L, 0, 0), (0, 2 * half, 0), 0.9 * dens),  # floor
        _rect(rng, (x1, -half, 0.0), (0, 2 * half, 0), (0, 0, 3.5), 1.3 * dens),  # end wall
    ]
    # pillars and boxes along both walls, one every ~4 m
    n_obj = max(2, int(L / 4.0))
    for k in range(n_obj):
        x = x0 + (k + rng.random()) * L / n_obj
        side = 1.0 if rng.random() < 0.5 else -1.0
        y = side * (half - 0.4 - 0.6 * rng.random())
        if rng.random() < 0.5:
            pts.append(_pillar(rng, (x, y), 0.25, 3.0, 2.6 * dens))
        else:
            s = 0.4 + 0.5 * rng.random()
            pts.append(_box(rng, (x - s / 2, y - s / 2, 0.0), (x + s / 2, y + s / 2, s), 2.6 * dens))
    return np.concatenate(pts)


def _hall(rng, path, route, dens):
    lo = path.min(axis=0) - np.array([5.0, 5.0, 0.0])
    hi = path.max(axis=0) + np.array([5.0, 5.0, 0.0])
    lo[2], hi[2] = 0.0, 5.0
    pts = [_box(rng, lo, hi, 1.2 * dens, faces=("x-", "x+", "y-", "y+", "z-", "z+"))]
    # pillars inside the hall, kept away from the path below
    for _ in range(14):
        xy = lo[:2] + rng.random(2) * (hi[:2] - lo[:2])
        pts.append(_pillar(rng, xy, 0.3, 5.0, 2.0 * dens))
    return np.concatenate(pts)


def _room(rng, path, route, dens):
    c = path[0]
    lo = np.array([c[0] - 3.0, c[1] - 3.2, 0.0])
    hi = np.array([c[0] + 4.5, c[1] + 3.2, 3.0])
    pts = [_box(rng, lo, hi, 3.3 * dens, faces=("x-", "x+", "y-", "y+", "z-", "z+"))]
    for _ in range(6):   # boxes on the floor in front and to the sides
        x = c[0] + 2.3 + 1.8 * rng.random()
        y = c[1] - 2.5 + 5.0 * rng.random()
        s = 0.3 + 0.5 * rng.random()
        pts.append(_box(rng, (x - s / 2, y - s / 2, 0.0), (x + s / 2, y + s / 2, s), 7.0 * dens))
    return np.concatenate(pts)


_LAYOUTS = {"ground": _ground, "hall": _hall, "room": _room}


def make_world(route, rng: np.random.Generator, n_landmarks: int | None = None,
               density: float = 1.0) -> World:
    """Landmarks for ``route``. ``density`` scales the points per square metre; with
    ``n_landmarks`` exactly that many are kept (a random subset of a denser draw)."""
    path = route.path_samples(step_m=0.25)
    layout = _LAYOUTS[route.kind]
    pts = layout(rng, path, route, density)
    tree = cKDTree(path)
    dist, _ = tree.query(pts)
    pts = pts[dist >= MIN_DIST_M]
    if n_landmarks is not None:
        n_landmarks = int(n_landmarks)
        if n_landmarks > len(pts):
            scale = 1.3 * n_landmarks / max(1, len(pts))
            return make_world(route, rng, n_landmarks, density * scale)
        pts = pts[np.sort(rng.choice(len(pts), n_landmarks, replace=False))]
    n = len(pts)
    priority = rng.random(n)
    contrast = np.where(rng.random(n) < 0.7, 1.0, -1.0) * (0.5 + 0.5 * rng.random(n))
    size = 0.03 + 0.04 * rng.random(n)
    return World(pts, priority, contrast, size)
