"""The marginalisation prior: what the window knows about its variables from everything
that has left it, as a dense Gaussian in local coordinates.

Owns: the prior's keys, dims, information H, vector g and linearisation point, and every
operation on them: its normal equations and cost at given values, marginalising keys out
of it (a dropped frame), the td random walk (variance added, Woodbury), re-opening td after
a clock step, td's covariance from it. Must not touch: the window's values or factors (the
caller passes values in and builds a new Prior at each marginalisation)."""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, T, V, X

from .linalg import schur_eliminate
from .window import STATE_DIM, local_delta, rows, value_of

# Ridges of the small solves on the prior: the theta block when it is marginalised out of
# the prior for the window-alone td sigma, and the prior's H when its theta covariance is
# read (H may be singular in the gauge directions the first keyframe's prior left).
THETA_RIDGE = 1e-12
COV_RIDGE = 1e-9


@dataclass
class Prior:
    """Dense Gaussian on `keys` in local coordinates at `lin` (0.5 dx'H dx - g'dx)."""
    keys: list
    dims: list
    H: np.ndarray
    g: np.ndarray
    lin: gtsam.Values

    @classmethod
    def at(cls, keys: list, dims: list, H: np.ndarray, g: np.ndarray, values: gtsam.Values) -> "Prior":
        """A prior on keys linearised at their current values."""
        lin = gtsam.Values()
        for key in keys:
            lin.insert(key, value_of(values, key))
        return cls(keys, dims, H, g, lin)

    def offset(self, key) -> int:
        """Index of key's first dimension in H and g."""
        o = 0
        for k, d in zip(self.keys, self.dims):
            if k == key:
                return o
            o += d
        raise KeyError(key)

    def dx(self, values: gtsam.Values) -> np.ndarray:
        return np.concatenate([local_delta(self.lin, values, k) for k in self.keys])

    def cost(self, values: gtsam.Values, dx=None) -> float:
        dx = self.dx(values) if dx is None else dx
        return 0.5 * float(dx @ self.H @ dx) - float(self.g @ dx)

    def system(self, values: gtsam.Values, off: dict, N: int, n_theta: int, drop_theta=False, dx=None):
        """The prior's normal equations (H, g) in the window's layout `off` (size N) and its
        cost at values (dx: self.dx(values) when the caller has it). With drop_theta: only
        its information about the states (theta marginalised out, g left zero, cost 0): the
        window-alone td sigma must not see the prior's td.
        H is the same read-only array for every call with the same layout until the prior
        changes (it does not depend on values): a solve asks for it 4-5 times a frame."""
        g = np.zeros(N)
        cache = self.__dict__.setdefault("_cache", {})
        ck = (tuple(off.items()), N, drop_theta)
        if ck not in cache:
            cache[ck] = (self._layout_H(off, N, n_theta, drop_theta), rows(off, self.keys))
        H, idx = cache[ck]
        if drop_theta and T(0) in self.keys:
            return H, g, 0.0
        if dx is None:
            dx = self.dx(values)
        g[idx] += self.g - self.H @ dx
        return H, g, self.cost(values, dx)

    def _layout_H(self, off: dict, N: int, n_theta: int, drop_theta: bool) -> np.ndarray:
        H = np.zeros((N, N))
        idx = rows(off, self.keys)
        Hp = self.H
        if drop_theta and T(0) in self.keys:
            o = self.offset(T(0))
            th = np.arange(o, o + n_theta)
            keep = np.setdiff1d(np.arange(Hp.shape[0]), th)
            Htt = Hp[np.ix_(th, th)] + THETA_RIDGE * np.eye(len(th))
            Hk = Hp[np.ix_(keep, keep)] - Hp[np.ix_(keep, th)] @ np.linalg.solve(Htt, Hp[np.ix_(th, keep)])
            _place(H, idx[keep], Hk)
        else:
            _place(H, idx, Hp)
        H.flags.writeable = False
        return H

    def _changed(self):
        self.__dict__.pop("_cache", None)

    def marginalise(self, drop_keys: list):
        """Marginalise drop_keys out (Schur complement): a frame dropped as no keyframe."""
        m = np.concatenate([np.arange(self.offset(k), self.offset(k) + d)
                            for k, d in zip(self.keys, self.dims) if k in drop_keys])
        self._changed()
        self.H, self.g, _ = schur_eliminate(self.H, self.g, m)
        kept = [(k, d) for k, d in zip(self.keys, self.dims) if k not in drop_keys]
        self.keys = [k for k, _ in kept]
        self.dims = [d for _, d in kept]
        for k in drop_keys:
            self.lin.erase(k)

    def inflate_td(self, q: float):
        """Add variance q to td: H' = H - H e (1/q + e'He)^-1 e'H (Woodbury, valid for a
        singular H), mean unchanged."""
        if T(0) not in self.keys:
            return
        self._changed()
        o = self.offset(T(0))
        He = self.H[:, o].copy()
        denom = 1.0 / q + He[o]
        self.H = self.H - np.outer(He, He) / denom
        self.g = self.g - He * (self.g[o] / denom)

    def reopen_td(self, var: float, td_now: float):
        """After a clock step the prior's td is not just uncertain, it is another quantity:
        its information about td AND its coupling to the states (fitted under the old offset,
        where moving td moved the poses along their velocity) are removed by marginalising td
        out (Schur complement on its row), then td gets a fresh, independent prior of
        variance var about td_now. (Adding variance alone, Woodbury, keeps the coupling:
        measured, td then covered only 27 of 40 ms in 5 s.)"""
        if T(0) not in self.keys:
            return
        self._changed()
        o = self.offset(T(0))
        h = self.H[:, o].copy()
        hoo = float(h[o])
        self.H = self.H.copy()
        if hoo > 0:
            self.H = self.H - np.outer(h, h) / hoo
            self.g = self.g - h * (self.g[o] / hoo)
        self.H[o, :] = 0.0
        self.H[:, o] = 0.0
        self.H[o, o] = 1.0 / var
        self.g[o] = 0.0                  # centred on the current value (lin + dx of the prior)
        # the residual for td is measured from the linearisation point: put that at td_now
        # so the fresh prior is centred there
        lin_th = np.asarray(self.lin.atVector(T(0)), float).copy()
        lin_th[0] = float(td_now)
        self.lin.update(T(0), lin_th)

    def theta_cov(self, n_theta: int) -> np.ndarray | None:
        """Covariance of the time parameters from the prior alone (None: not in the prior)."""
        if T(0) not in self.keys:
            return None
        o = self.offset(T(0))
        n = self.H.shape[0]
        E = np.zeros((n, n_theta))
        E[o:o + n_theta] = np.eye(n_theta)
        return np.linalg.solve(self.H + COV_RIDGE * np.eye(n), E)[o:o + n_theta]


def _place(H: np.ndarray, idx: np.ndarray, M: np.ndarray):
    """H[idx, idx] = M for distinct rows idx of a zero H, as block copies of idx's contiguous
    runs (a prior's rows are a few runs of the layout: its keyframes, theta, ...), not one
    fancy-indexed scatter of the whole block (~4x faster for 10 keyframes)."""
    cut = np.nonzero(np.diff(idx) != 1)[0] + 1
    starts = np.concatenate([[0], cut]).astype(int)
    ends = np.concatenate([cut, [idx.size]]).astype(int)
    runs = [(int(idx[a]), int(a), int(b - a)) for a, b in zip(starts, ends)]
    for (r0, p0, n), (c0, q0, m) in itertools.product(runs, repeat=2):
        H[r0:r0 + n, c0:c0 + m] = M[p0:p0 + n, q0:q0 + m]


def marginal_prior(H: np.ndarray, g: np.ndarray, rest: list, n_theta: int, ext: bool,
                   values: gtsam.Values, kept: list = (), first: Prior | None = None) -> Prior:
    """The prior after marginalising the oldest keyframe: (H, g) are the normal equations of
    everything touching it, in the window's layout (its 15 dims first), at values; the Schur
    complement of those dims is the prior on the rest of the window (keyframes `rest`, then
    theta, the extrinsic and the kept landmarks' points, keys `kept`), linearised at values.
    With `first` (first-estimate Jacobians: the prior before), a key that was already in it
    keeps its linearisation point there (its first estimate) and g is moved to that point
    (g + H d, d = values - first estimate in local coordinates, so the prior's gradient at
    values is the Schur complement's); the others are linearised at values."""
    Hn, gn, _ = schur_eliminate(H, g, np.arange(0, STATE_DIM))
    keys, dims = [], []
    for kf in rest:
        for key, d in ((X(kf.id), 6), (V(kf.id), 3), (B(kf.id), 6)):
            keys.append(key)
            dims.append(d)
    keys.append(T(0))
    dims.append(n_theta)
    if ext:
        keys.append(C(0))
        dims.append(6)
    keys += list(kept)
    dims += [3] * len(kept)
    pr = Prior.at(keys, dims, Hn, gn, values)
    if first is not None:
        d = []
        for key, dim in zip(keys, dims):
            if key in first.keys:
                pr.lin.update(key, value_of(first.lin, key))
                d.append(local_delta(pr.lin, values, key))
            else:
                d.append(np.zeros(dim))
        pr.g = gn + Hn @ np.concatenate(d)
    return pr
