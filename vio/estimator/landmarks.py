"""The window's landmarks: explicit world points, one per track *chunk*.

A chunk collects a track's observations while its first keyframe is in the window and is
marginalised with that keyframe; the track then continues as a new chunk initialised at the
old estimate. Every observation enters the estimator exactly once (no double counting) and
each keeps its own td shift (Qin & Shen 2018), which anchored inverse depth would not (its
anchor observation is treated as exact).

Owns: the chunk table (point, state, first keyframe, track, whether it has an initial
point), the per-track memory (current chunk, last point, the seed ray from before the
window) and triangulation. Must not touch: values, factors, the prior; poses come in as
arrays. Chunk states: 0 free slot / dead, 1 pending (not triangulated), 2 active.

A *kept* chunk (window.kept_landmarks) is not consumed with its first keyframe: its point
becomes a variable of the prior (key L(kept_key), OpenVINS's SLAM features) and the track
goes on adding observations to it, so a point seen for longer than the window is still
one point - the information a long track carries about td and scale (measured: a track
cut per window loses ~80 % of a 1.4 m/s slalom's td information). It is retired (its
point marginalised out of the prior) once no window frame observes it."""
from __future__ import annotations

import numpy as np

PENDING, ACTIVE = 1, 2
# the table is compacted only once it has this many slots, and most of them are dead
COMPACT_MIN_SLOTS = 4096
# a pending chunk that does not fit its rays loses its worst observation and is tried again
# at once, at most this many times per call (each round drops one observation per chunk)
TRIANGULATION_ROUNDS = 4


class Landmarks:
    def __init__(self, cfg_vision: dict):
        self.vc = cfg_vision
        self._cap = 0
        self.P = np.zeros((0, 3))
        self.state = np.zeros(0, np.int8)
        self.first = np.zeros(0, np.int64)
        self.track = np.zeros(0, np.int64)
        self.has_init = np.zeros(0, bool)
        self.kept_key = np.zeros(0, np.int64)   # -1, or the id of the chunk's prior variable L(id)
        self.n = 0
        self.next_key = 0
        self.track_chunk: dict[int, int] = {}
        self.track_point: dict[int, np.ndarray] = {}
        self.track_seed: dict[int, tuple] = {}   # track -> (camera centre, world ray) before the window

    def __deepcopy__(self, memo):
        """A copy later frames do not change (Estimator.snapshot): the arrays copied, the
        per-track dicts copied one level (their values are never changed in place, only
        replaced). copy.deepcopy's generic walk took 10 ms per snapshot on a 250-track
        sequence, 4 % of the run."""
        new = object.__new__(Landmarks)
        for k, v in self.__dict__.items():
            new.__dict__[k] = v.copy() if isinstance(v, (np.ndarray, dict)) else v
        return new

    def new(self, track: int, first: int, P=None) -> int:
        if self.n >= self._cap:
            cap = max(1024, 2 * self._cap)
            for name, dt, shape in (("P", float, (cap, 3)), ("state", np.int8, (cap,)),
                                    ("first", np.int64, (cap,)), ("track", np.int64, (cap,)),
                                    ("has_init", bool, (cap,)), ("kept_key", np.int64, (cap,))):
                old = getattr(self, name)
                new = np.zeros(shape, dt)
                new[: old.shape[0]] = old
                setattr(self, name, new)
            self._cap = cap
        c = self.n
        self.n += 1
        self.state[c] = PENDING
        self.first[c] = first
        self.track[c] = track
        # (a slot can be a reused one after compact: everything is set here)
        self.P[c] = 0.0 if P is None else P
        self.has_init[c] = P is not None
        self.kept_key[c] = -1
        return c

    def attach(self, kf):
        """Give each observation of kf its track's chunk (a new one when the track has none)."""
        for j, tid in enumerate(kf.track_ids.tolist()):
            c = self.track_chunk.get(tid)
            if c is None or self.state[c] == 0:
                c = self.new(tid, kf.id, self.track_point.get(tid))
                self.track_chunk[tid] = c
            kf.chunk[j] = c

    def seed(self, points: dict, window: list):
        """World points of tracks known before the window (from the initialisation): the
        chunks of the window's frames start from them instead of waiting for triangulation."""
        for tid, P in points.items():
            self.track_point[int(tid)] = np.asarray(P, float)
        for kf in window:
            for c in kf.chunk:
                t = int(self.track[c])
                if c >= 0 and t in self.track_point:
                    self.P[c] = self.track_point[t]
                    self.has_init[c] = True

    def triangulate_pending(self, window: list, Rwc: np.ndarray, pwc: np.ndarray, sigma_n: float,
                            residual_scale: float, counters):
        """Triangulate (or re-admit) pending chunks from the camera poses (Rwc, pwc) of the
        window's frames: a point needs min_parallax_deg of parallax (with the track's seed ray
        from before the window), a depth within [min_depth_m, max_depth_m] in every frame and
        must fit the rays it was made from (presolve_gate_factor x chi2_gate). A chunk that
        does not fit loses its worst observation and is tried again at once from the rest,
        up to TRIANGULATION_ROUNDS times. Why at once: one observation a solve, with frames
        propagated between keyframe solves (window.max_iterations_not_keyframe 0), left 12 %
        of a 30 %-bad-match slalom's observations pending until they left the window (10,337
        against 727 when every frame was solved): ATE 0.057 m over 6 seeds (0.044 solving
        every frame), with the rounds 0.037 m."""
        for _ in range(TRIANGULATION_ROUNDS):
            if not self._triangulate_round(window, Rwc, pwc, sigma_n, residual_scale, counters):
                break

    def _triangulate_round(self, window: list, Rwc: np.ndarray, pwc: np.ndarray, sigma_n: float,
                           residual_scale: float, counters) -> int:
        """One round of triangulate_pending; returns how many observations it dropped (0:
        another round would change nothing)."""
        vc = self.vc
        # vectorised over the pending chunks (a Python loop per chunk was 9 % of a run)
        cs, ws, xs, jss = [], [], [], []
        for w, kf in enumerate(window):
            m = (kf.chunk >= 0) & (self.state[np.maximum(kf.chunk, 0)] == PENDING)
            js = np.nonzero(m)[0]
            cs.append(kf.chunk[js])
            ws.append(np.full(js.size, w))
            xs.append(kf.xy[js])
            jss.append(js)
        c_all = np.concatenate(cs)
        if not c_all.size:
            return 0
        w_all = np.concatenate(ws)
        xy_all = np.concatenate(xs)
        j_all = np.concatenate(jss)
        # group the observations by chunk, in window order within a chunk
        order = np.argsort(c_all, kind="stable")
        c_all, w_all, xy_all, j_all = c_all[order], w_all[order], xy_all[order], j_all[order]
        chunks, start, count = np.unique(c_all, return_index=True, return_counts=True)
        init = self.has_init[chunks]
        # a chunk needs 2 observations with an initial point, 3 without
        go = count >= np.where(init, 2, 3)
        if not go.any():
            return 0
        # unit rays of every observation in the world
        h = np.column_stack([xy_all, np.ones(xy_all.shape[0])])
        d = np.einsum("nij,nj->ni", Rwc[w_all], h)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        ci = np.repeat(np.arange(chunks.size), count)            # chunk index per observation
        pos = np.arange(c_all.size) - start[ci]                   # position within its chunk
        P = self.P[chunks].copy()
        new = go & ~init
        ok = go.copy()
        if new.any():
            # rays of the track from before the window (its seed) lengthen the baseline: at low
            # speed the window alone rarely has the parallax to triangulate. Padded per chunk:
            # slot 0 the seed (or nothing), then the window's rays
            ni = np.nonzero(new)[0]
            M = int(count[ni].max()) + 1
            R = np.zeros((ni.size, M, 3))           # rays
            C_ = np.zeros((ni.size, M, 3))          # camera centres
            has = np.zeros((ni.size, M), bool)
            row = np.full(chunks.size, -1)
            row[ni] = np.arange(ni.size)
            sel = row[ci] >= 0
            R[row[ci[sel]], pos[sel] + 1] = d[sel]
            C_[row[ci[sel]], pos[sel] + 1] = pwc[w_all[sel]]
            has[row[ci[sel]], pos[sel] + 1] = True
            for r_, c in enumerate(chunks[ni]):
                seed = self.track_seed.get(int(self.track[c]))
                if seed is not None:
                    C_[r_, 0], R[r_, 0], has[r_, 0] = seed[0], seed[1], True
            cos = np.einsum("cmi,cni->cmn", R, R)
            cos[~(has[:, :, None] & has[:, None, :])] = 1.0
            par = cos.min(axis=(1, 2)) <= np.cos(np.deg2rad(vc["min_parallax_deg"]))
            A = np.eye(3)[None, None] - R[:, :, :, None] * R[:, :, None, :]
            A *= has[:, :, None, None]
            As = A.sum(1)
            b = np.einsum("cmij,cmj->ci", A, C_)
            if par.any():
                P[ni[par]] = np.linalg.solve(As[par], b[par][:, :, None])[:, :, 0]
            ok[ni[~par]] = False                                   # not enough parallax yet
        # every observation's point in its camera; a point must fit the rays it was made from
        # (a kept estimate after its chunk lost observations, or a triangulation from a bad
        # match, can sit 0.23 m from the camera with a 900 px error in another frame: admitted,
        # its 1/depth^2 image velocity gave td a fake 0.5 ms sigma and a 10 ms jump)
        Pc = np.einsum("nji,nj->ni", Rwc[w_all], P[ci] - pwc[w_all])
        zc = Pc[:, 2]
        gross = float(vc["presolve_gate_factor"]) * float(vc["chi2_gate"]) * max(1.0, residual_scale)
        with np.errstate(divide="ignore", invalid="ignore"):
            e2 = (((Pc[:, :2] / zc[:, None] - xy_all) / sigma_n) ** 2).sum(1)
        bad_obs = (zc < vc["min_depth_m"]) | (zc > vc["max_depth_m"]) | ~(e2 <= gross)
        bad = np.zeros(chunks.size, bool)
        np.logical_or.at(bad, ci, bad_obs)
        fail = ok & bad
        self.has_init[chunks[fail & init]] = False                 # retry from scratch
        counters.chunks_rejected_depth += int((fail & ~init).sum())
        # ... and one that does not fit its rays (a bad match pulls the point, so that often
        # no ray fits: not only a point too far or behind the cameras) loses its worst
        misfit = np.zeros(chunks.size, bool)
        np.logical_or.at(misfit, ci, ~(e2 <= gross))
        dropped = self._drop_worst(fail & ~init & (count > 3) & misfit, ci, e2, window, w_all, j_all, counters)
        good = ok & ~bad
        self.P[chunks[good]] = P[good]
        self.state[chunks[good]] = ACTIVE
        return dropped

    @staticmethod
    def _drop_worst(which: np.ndarray, ci, e2, window, w_all, j_all, counters) -> int:
        """Each chunk of `which` (new triangulations with a ray they do not fit, at least 4
        observations) loses its worst observation, the largest reprojection error (a
        non-finite one: behind the camera plane); it stays pending and is triangulated again
        from the rest (triangulate_pending's next round). Returns how many it dropped. Why:
        a chunk is refused if any one of its observations is a bad match, and stays refused
        while that observation is in the window; with 30 % displaced matches 70 % of the chunks never entered (a 1.4 m/s
        slalom: 610 chunks used instead of 2043, td sigma 1.4 ms instead of 0.7)."""
        rows = np.nonzero(which[ci])[0]
        if not rows.size:
            return 0
        score = np.where(np.isfinite(e2[rows]), e2[rows], np.inf)
        order = rows[np.lexsort((score, ci[rows]))]               # by chunk, worst last
        worst = order[np.r_[ci[order][1:] != ci[order][:-1], True]]
        for n in worst:
            window[int(w_all[n])].chunk[int(j_all[n])] = -1
        counters.obs_rejected_triangulation += int(worst.size)
        return int(worst.size)

    def drop_observations(self, window: list, ob: dict, bad: np.ndarray):
        """Take the observations `bad` of `ob` out of their chunks for good; chunks left with
        fewer than 2 observations go back to pending (re-triangulated later)."""
        for n in np.nonzero(bad)[0]:
            kf = window[int(ob["w"][n])]
            j = np.nonzero(kf.chunk == ob["cid"][n])[0]
            kf.chunk[j] = -1
        cnt = np.bincount(ob["lm"][~bad], minlength=len(ob["uniq"]))
        for li in np.nonzero(cnt < 2)[0]:
            if self.kept_key[ob["uniq"][li]] < 0:      # a kept point has its prior
                self.state[ob["uniq"][li]] = PENDING

    def frame_dropped(self, window: list, b, c):
        """Frame b left the window without its observations (no keyframe, c is the frame
        after it): chunks that started at b start at c (or end); active chunks left with
        fewer than two observations go back to pending, keeping their point."""
        in_c = set(c.track_ids.tolist())
        for j in np.nonzero(b.chunk >= 0)[0]:
            ch = int(b.chunk[j])
            if self.first[ch] == b.id:
                if int(b.track_ids[j]) in in_c:
                    self.first[ch] = c.id
                else:
                    self.state[ch] = 0
        self.frame_removed(window, b)

    def frame_removed(self, frames: list, b):
        """Frame b's observations left (frames: the observing frames without it): its
        active chunks left with fewer than two observations go back to pending, keeping
        their point."""
        cnt = {}
        for kf in frames:
            for ch in kf.chunk[kf.chunk >= 0].tolist():
                cnt[ch] = cnt.get(ch, 0) + 1
        for ch in set(b.chunk[b.chunk >= 0].tolist()):
            if self.state[ch] == ACTIVE and cnt.get(ch, 0) < 2 and self.kept_key[ch] < 0:
                self.state[ch] = PENDING
                self.has_init[ch] = True

    def frame_to_satellite(self, b, a):
        """Frame b left the window as a satellite of keyframe a (vio.estimator.satellites):
        its observations stay; chunks that started at b are marginalised with a, as b is."""
        for ch in b.chunk[b.chunk >= 0].tolist():
            if self.first[ch] == b.id:
                self.first[ch] = a.id

    def keep(self, c: int) -> int:
        """Chunk c outlives its first keyframe: its point becomes the prior variable
        L(returned key) and it anchors no keyframe any more."""
        k = self.next_key
        self.next_key += 1
        self.kept_key[c] = k
        self.first[c] = -1
        return k

    def chunk_of_key(self, key: int) -> int:
        return int(np.nonzero(self.kept_key[: self.n] == key)[0][0])

    def retire(self, c: int, counters):
        """Kept chunk c leaves the prior (no window frame observes it any more)."""
        self.track_point[int(self.track[c])] = self.P[c].copy()
        self.kept_key[c] = -1
        self.state[c] = 0
        counters.landmarks_retired += 1

    def consume(self, chunks: np.ndarray, counters):
        """Chunks marginalised with their first keyframe: their tracks keep the point."""
        for c in chunks:
            self.track_point[int(self.track[c])] = self.P[c].copy()
            self.state[c] = 0
            counters.chunks_consumed += 1

    def oldest_leaves(self, kf0, next_id: int, R0: np.ndarray, c0: np.ndarray, counters):
        """The oldest keyframe kf0 (camera rotation R0, centre c0) is marginalised: its pending
        chunks lose that observation, keep the oldest ray of their track as a seed (the
        longest baseline) and start at the next keyframe next_id."""
        pend = (kf0.chunk >= 0) & (self.state[kf0.chunk] == PENDING)
        counters.obs_unused_pending += int(pend.sum())
        for j in np.nonzero(pend)[0]:
            t = int(kf0.track_ids[j])
            if t not in self.track_seed:
                d0 = R0 @ np.r_[kf0.xy[j], 1.0]
                self.track_seed[t] = (c0.copy(), d0 / np.linalg.norm(d0))
        for c in kf0.chunk[pend]:
            self.first[c] = next_id
            known = int(self.track[c]) in self.track_point
            self.has_init[c] = self.has_init[c] or known
            if known:
                self.P[c] = self.track_point[int(self.track[c])]

    def forget_gone_tracks(self, window: list):
        """Drop the point and seed ray of tracks no window frame observes any more (a track id
        is not reused once its track ends): without this the two dicts grew by ~2.5 MB per
        minute of a 150-track sequence, for tracks long gone."""
        if not window:
            return
        live = set(np.concatenate([kf.track_ids for kf in window]).tolist())
        for d in (self.track_point, self.track_seed, self.track_chunk):
            if len(d) > len(live):
                for t in [t for t in d if t not in live]:
                    del d[t]
        self.compact(window)

    def compact(self, window: list):
        """Renumber the chunks still referenced (by a window frame's observation, a track's
        current chunk, or not yet consumed) to 0..n-1 once the dead ones are most of the
        table: the per-chunk arrays otherwise grew by ~13,000 chunks a minute for good."""
        n = self.n
        if n < COMPACT_MIN_SLOTS:
            return
        # the live chunks include every track's current one and every chunk in use: when
        # those alone are more than a quarter, no need to collect them all (np.unique of the
        # window's chunks at every marginalisation)
        if 4 * max(len(self.track_chunk), int(np.count_nonzero(self.state[:n]))) > n:
            return
        refs = [kf.chunk[kf.chunk >= 0] for kf in window]
        refs.append(np.fromiter(self.track_chunk.values(), np.int64, len(self.track_chunk)))
        refs.append(np.nonzero(self.state[:n] != 0)[0])
        live = np.unique(np.concatenate(refs))
        if 4 * live.size > n:
            return
        remap = np.full(n, -1, np.int64)
        remap[live] = np.arange(live.size)
        for name in ("P", "state", "first", "track", "has_init", "kept_key"):
            a = getattr(self, name)
            a[:live.size] = a[live]
        for kf in window:
            m = kf.chunk >= 0
            kf.chunk[m] = remap[kf.chunk[m]]
        self.track_chunk = {t: int(remap[c]) for t, c in self.track_chunk.items()}
        self.n = int(live.size)
