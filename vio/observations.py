"""Per-frame feature observations for the initialiser and the estimator, built on demand.

obs[f] is (track_ids int64, xy normalised (n,2), vel [1/s] (n,2), row - H/2 (n,), raw uv (n,2))
for frame f. The sequence's observations are kept once, compactly (track ids as int32 when they
fit, pixels as float32: 12 bytes per observation, 1e-4 px resolution at 1000 px), and a frame's
tuple is made when asked for, with a small cache of recent frames (the initialiser revisits its
window, the estimator re-reads the previous frame). Why not a list of tuples made up front: that
costs ~100 bytes per observation, 18 MB per minute of a 150-track 20 Hz sequence, so resident
memory grew with the length of the recording.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np


class FrameObservations:
    CACHE_FRAMES = 512

    def __init__(self, ids: np.ndarray, uv: np.ndarray, bounds: np.ndarray, t_s: np.ndarray,
                 undistort, height: float):
        """ids (K,), uv (K,2) sorted by frame; frame f owns rows bounds[f]:bounds[f+1];
        t_s (F,) frame times; undistort(uv (n,2) float64) -> xy (n,2)."""
        ids = np.asarray(ids)
        small = ids.size == 0 or (ids.min() >= np.iinfo(np.int32).min
                                  and ids.max() <= np.iinfo(np.int32).max)
        self._ids = ids.astype(np.int32 if small else np.int64)
        self._uv = np.asarray(uv, np.float32)
        self._bounds = np.asarray(bounds, np.int64)
        self._t = np.asarray(t_s, np.float64)
        self._undistort = undistort
        self._half_h = float(height) / 2.0
        self._xy_cache: OrderedDict = OrderedDict()
        self._cache: OrderedDict = OrderedDict()

    def __len__(self) -> int:
        return int(self._t.shape[0])

    def tracks_per_frame(self) -> np.ndarray:
        """How many tracks each frame observes (no undistortion, no copy of the tracks)."""
        return np.diff(self._bounds)

    def _rows(self, f: int):
        a, b = self._bounds[f], self._bounds[f + 1]
        return self._ids[a:b].astype(np.int64), self._uv[a:b].astype(np.float64)

    def _xy(self, f: int) -> np.ndarray:
        xy = self._xy_cache.get(f)
        if xy is None:
            _, uv = self._rows(f)
            xy = self._undistort(uv) if uv.shape[0] else np.zeros((0, 2))
            self._xy_cache[f] = xy
            if len(self._xy_cache) > self.CACHE_FRAMES:
                self._xy_cache.popitem(last=False)
        return xy

    def __getitem__(self, f):
        if isinstance(f, slice):
            return [self[k] for k in range(*f.indices(len(self)))]
        f = int(f)
        if f < 0:
            f += len(self)
        if not 0 <= f < len(self):
            raise IndexError(f)
        hit = self._cache.get(f)
        if hit is not None:
            self._cache.move_to_end(f)
            return hit
        tid, uv = self._rows(f)
        xy = self._xy(f)
        vel = np.zeros_like(xy)
        if f > 0:
            dt = self._t[f] - self._t[f - 1]
            pid, _ = self._rows(f - 1)
            _, ia, ib = np.intersect1d(tid, pid, return_indices=True)
            if dt > 0 and ia.size:
                vel[ia] = (xy[ia] - self._xy(f - 1)[ib]) / dt
        out = (tid, xy, vel, uv[:, 1] - self._half_h, uv)
        self._cache[f] = out
        if len(self._cache) > self.CACHE_FRAMES:
            self._cache.popitem(last=False)
        return out

    def __iter__(self):
        for f in range(len(self)):
            yield self[f]
