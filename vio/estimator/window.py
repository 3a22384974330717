"""The window's bookkeeping: the Keyframe record and the layout of the dense system.

Owns: the Keyframe dataclass and the mapping from GTSAM keys to rows of the dense system
(15 rows per keyframe: pose 6, velocity 3, bias 6; then the global block: the time
parameters theta, and the camera extrinsic when it is a state; then 3 rows per kept
landmark point L(k)). Must not touch: values,
factors, the prior (vio.estimator.core owns them)."""
from __future__ import annotations

import copy
import functools
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, L, T, V, X

STATE_DIM = 15          # per keyframe: pose (6, GTSAM tangent [rot, trans]), velocity (3), bias (6)


@dataclass
class Keyframe:
    id: int
    t_cam: float            # camera stamp, seconds from the sequence reference (camera clock)
    coeff: np.ndarray       # frame-level coefficients of theta (row term excluded)
    s_lin: float            # time shift used to cut this keyframe's instant
    track_ids: np.ndarray
    xy: np.ndarray          # (n,2) undistorted normalised coordinates
    vel: np.ndarray         # (n,2) image velocity [1/s] in normalised coordinates
    row_c: np.ndarray       # (n,) row - H/2 [px]
    chunk: np.ndarray       # (n,) chunk id per observation (-1: none)
    static: bool = False
    is_keyframe: bool | None = None   # decided when it becomes the second newest

    @property
    def t_state(self) -> float:
        return self.t_cam + self.s_lin

    def __deepcopy__(self, memo):
        """A snapshot's copy (Estimator.snapshot): only `chunk` is changed in place later
        (observations leave their chunks, compaction renumbers them); the other arrays are
        only ever replaced, so they are shared. copy.deepcopy's generic walk over every
        frame's arrays was 4 % of a run."""
        new = object.__new__(Keyframe)          # (copy.copy's reduce protocol: ~3x the time)
        new.__dict__.update(self.__dict__)
        new.chunk = self.chunk.copy()
        return new


def layout(window: list, n_theta: int, ext: bool, kept: list = ()):
    """key -> (first row, dims) for every variable of the window, and the system size; the
    kept landmarks' points L(k) (k in `kept`, 3 rows each) come last."""
    off = {}
    for w, kf in enumerate(window):
        off[X(kf.id)] = (STATE_DIM * w, 6)
        off[V(kf.id)] = (STATE_DIM * w + 6, 3)
        off[B(kf.id)] = (STATE_DIM * w + 9, 6)
    n = STATE_DIM * len(window)
    off[T(0)] = (n, n_theta)
    if ext:
        off[C(0)] = (n + n_theta, 6)
    n += n_theta + (6 if ext else 0)
    for i, k in enumerate(kept):
        off[L(k)] = (n + 3 * i, 3)
    return off, n + 3 * len(kept)


def rows(off: dict, keys) -> np.ndarray:
    """The rows of `keys` in the layout `off`, concatenated in the order given."""
    return np.concatenate([np.arange(off[k][0], off[k][0] + off[k][1]) for k in keys])


def vision_rows(n_window: int, n_glob: int, bias: bool = False) -> np.ndarray:
    """Rows of the vision system's dims [pose 6 of every slot, global dims] in the layout;
    with bias (satellites, whose poses are the IMU's from their keyframe's bias) [pose 6 of
    every slot, bias 6 of every slot, global dims]."""
    idx = [np.arange(STATE_DIM * s, STATE_DIM * s + 6) for s in range(n_window)]
    if bias:
        idx += [np.arange(STATE_DIM * s + 9, STATE_DIM * s + 15) for s in range(n_window)]
    idx.append(np.arange(STATE_DIM * n_window, STATE_DIM * n_window + n_glob))
    return np.concatenate(idx)


def pose_arrays(values: gtsam.Values, window: list):
    """(R (n,3,3), p (n,3)) of the body poses of the window's keyframes in `values`."""
    Rs = np.empty((len(window), 3, 3))
    ps = np.empty((len(window), 3))
    for w, kf in enumerate(window):
        P = values.atPose3(X(kf.id))
        Rs[w] = P.rotation().matrix()
        ps[w] = P.translation()
    return Rs, ps


def to_vector_values(dx: np.ndarray, off: dict) -> gtsam.VectorValues:
    vv = gtsam.VectorValues()
    for k, (o, d) in off.items():
        vv.insert(k, dx[o:o + d])
    return vv


@functools.lru_cache(maxsize=4096)      # ~350,000 calls a 30 s run (the prior's dx), ~1 us each
def _kind(key) -> str:
    """The type of a window variable from its symbol: X, C Pose3; B ConstantBias; else vector."""
    sym = gtsam.Symbol(key).chr()
    return "pose" if sym in (ord("x"), ord("c")) else "bias" if sym == ord("b") else "vector"


def value_of(values: gtsam.Values, key):
    """A copy of a window variable, whatever its type (Pose3, ConstantBias or vector)."""
    kind = _kind(key)
    if kind == "pose":
        return values.atPose3(key)
    if kind == "bias":
        return values.atConstantBias(key)
    return np.asarray(values.atVector(key))


def local_delta(lin: gtsam.Values, values: gtsam.Values, key) -> np.ndarray:
    """values[key] in the local coordinates of lin[key] (the tangent the dense system uses)."""
    kind = _kind(key)
    if kind == "pose":
        return lin.atPose3(key).localCoordinates(values.atPose3(key))
    if kind == "bias":
        return values.atConstantBias(key).vector() - lin.atConstantBias(key).vector()
    return np.asarray(values.atVector(key)) - np.asarray(lin.atVector(key))
