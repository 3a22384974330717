"""The vision term: the window's observations, their td-aware reprojection residuals
linearised for all observations at once, and the elimination of the landmarks.

Each observation z is shifted along its image velocity v by the change of its time shift
(Qin & Shen 2018): z(theta) = z + (coeff.theta - s_lin) v, so the td Jacobian is the image
velocity (vio.factors.reprojection has the residual and its analytic Jacobians). The
residuals are whitened by the pixel sigma and Huber-weighted; the landmark blocks (3x3,
one landmark per observation) are eliminated by a block-diagonal Schur complement.

Owns: the observation arrays of one solve (`ob`, built from the window and the landmark
table), the robust weights and the vision normal equations over [pose dims of every
window slot, global dims]. Must not touch: values, factors, the prior, the landmark table
(it reads points; the caller writes them back)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.linalg.blas
import scipy.sparse

from vio.factors.reprojection import reprojection

from .landmarks import ACTIVE
from .kernels import chol_whiten, frame_spreads, image_velocity, mapped_normal_equations, minus_upper_symmetric, whitened_rows
from .linalg import inv3

# median of a chi-square with 2 degrees of freedom: a frame's (or the window's) residual
# spread is its median whitened squared error over this (1 when the noise model is right)
CHI2_2DOF_MEDIAN = 1.386
# ridge on each landmark's 3x3 information block (a point seen along nearly one ray)
LANDMARK_RIDGE = 1e-9
# a step that puts a landmark behind a camera costs this much per observation: refused
BEHIND_CAMERA_COST = 1e3
BEHIND_CAMERA_DEPTH_M = 1e-3


class VisionTerm:
    def __init__(self, cfg_vision: dict, focal: float, theta_models: list, ext: bool):
        self.vc = cfg_vision
        self.sigma_n = cfg_vision["pixel_sigma_px"] / focal
        self.huber = cfg_vision["huber_px"] / cfg_vision["pixel_sigma_px"]
        self.focal = focal
        self.theta_models = theta_models
        self.ext = ext
        self.residual_scale = 1.0        # the window's robust residual spread (reject_outliers)
        self._cat = None                 # _frame_arrays' cache

    # ------------------------------------------------------------------ observations
    def build(self, window: list, lmk, predicted_velocity=None) -> dict:
        """The observations of active chunks in the window, as flat arrays in keyframe
        order. predicted_velocity(ws, P_w) replaces the measured image velocities (the
        `vision.velocity: predicted` setting)."""
        cat = self._frame_arrays(window)
        chunk = np.concatenate([kf.chunk for kf in window]) if window else np.zeros(0, np.int64)
        sel = np.nonzero((chunk >= 0) & (lmk.state[chunk] == ACTIVE))[0]
        ws = cat["w"][sel]
        cids = chunk[sel]
        z, v, row, tids = cat["xy"][sel], cat["vel"][sel], cat["row"][sel], cat["tid"][sel]
        coeff = np.array([kf.coeff for kf in window], float).reshape(len(window), -1)[ws]
        if "rolling_shutter" in self.theta_models:
            coeff[:, self.theta_models.index("rolling_shutter")] = row
        s_lin = np.array([kf.s_lin for kf in window], float)[ws]
        tcam = cat["t_cam"][ws]
        uniq, lm = np.unique(cids, return_inverse=True)
        if self.vc["velocity"] == "predicted" and ws.size and predicted_velocity is not None:
            v = predicted_velocity(ws, lmk.P[uniq][lm])
        return dict(w=ws, cid=cids, lm=lm, uniq=uniq, z=z, v=v, coeff=coeff, s_lin=s_lin,
                    row=row, t_cam=tcam, track_id=tids)

    def _frame_arrays(self, window: list) -> dict:
        """The frames' observation arrays that do not change (points, velocities, rows, track
        ids, instants), concatenated in frame order, with each row's frame index: kept while
        the same frames with the same arrays are asked for (between window changes; build was
        a Python loop of ~10 concatenations over ~50 frames, twice per keyframe)."""
        key = [(kf, kf.xy, kf.vel, kf.row_c, kf.track_ids) for kf in window]
        c = self._cat
        if c is not None and len(c[0]) == len(key) and all(
                all(x is y for x, y in zip(k0, k1)) for k0, k1 in zip(c[0], key)):
            return c[1]
        n = [kf.xy.shape[0] for kf in window]
        e2 = np.zeros((0, 2))
        cat = {"w": np.repeat(np.arange(len(window)), n),
               "xy": np.concatenate([kf.xy for kf in window]) if window else e2,
               "vel": np.concatenate([kf.vel for kf in window]) if window else e2,
               "row": np.concatenate([kf.row_c for kf in window]) if window else np.zeros(0),
               "tid": np.concatenate([kf.track_ids for kf in window]) if window else np.zeros(0, np.int64),
               "t_cam": np.array([kf.t_cam for kf in window], float)}
        self._cat = (key, cat)
        return cat

    @staticmethod
    def subset(ob: dict, keep: np.ndarray) -> dict:
        """The observations `keep` of ob (a mask), landmarks renumbered: what build() gives
        once the others have left their chunks, without building again."""
        sub = {k: ob[k][keep] for k in ("w", "cid", "z", "v", "coeff", "s_lin", "row", "t_cam",
                                        "track_id")}
        sub["uniq"], sub["lm"] = np.unique(sub["cid"], return_inverse=True)
        return sub

    def frame_inliers(self, ob: dict, e2: np.ndarray) -> np.ndarray:
        """The observations the clock-step test uses (a mask over ob): in each frame, those
        within the outlier gate of that frame's own residual spread. A step shifts every
        observation of the newest frames together (their spread grows, they stay in); a bad
        match stands out from its frame. Why: with 30 % bad matches (an id switch stays on
        the wrong feature for frames) the newest frames' own td was pulled 18-51 ms away
        twice in a row, a false step; the window-wide gate of the outlier rejection would
        instead drop the very observations that carry a real step."""
        return e2 <= self.frame_gates(ob, e2)

    # ------------------------------------------------------------------ linearisation
    def linearise(self, ob, Rs, ps, Tbc, theta, P, n_glob: int, want_jac=True, mask_lm=None,
                  theta_free=True, mask_obs=None, jac_at=None, proj=None):
        """Whitened, robustly weighted vision terms at body poses (Rs, ps), extrinsic Tbc,
        time parameters theta and points P (of the observations of the landmarks mask_lm, or
        the observations mask_obs; default all). Returns the robust cost and (with want_jac)
        the blocks: Hll, gl (per landmark), Bt (the pose/global x landmark coupling, (D, 3, L):
        component-major, so that each component is a contiguous (D, L) plane), Hxx, gx over [pose
        dims of all slots, global dims (n_glob)]. jac_at = (Rs, ps, Tbc, P): the Jacobians
        are taken there instead (first-estimate Jacobians), the residuals, robust weights and
        cost stay those at (Rs, ps, Tbc, theta, P). With satellites (proj, a
        vio.estimator.satellites.FrameMap), Rs, ps and ob["w"] are the observing frames,
        and the blocks are over the window slots that proj maps them onto."""
        nW = Rs.shape[0]
        sel = slice(None) if mask_lm is None else mask_lm[ob["lm"]]
        if mask_obs is not None:
            sel = mask_obs
        w = ob["w"][sel]
        lm = ob["lm"][sel]
        ng = n_glob
        nL = P.shape[0]
        k = self.huber
        if jac_at is None:
            # the common case: residuals, robust weights and whitened rows in one compiled
            # pass (vio.estimator.kernels.whitened_rows; tests/test_kernels.py holds it to
            # the numpy definition below)
            _, depth, e, F = self._kernel_rows(ob, sel, Rs, ps, Tbc, theta, P, want_jac, theta_free)
        else:
            args = (ob["z"][sel], ob["v"][sel], ob["coeff"][sel], ob["s_lin"][sel], theta)
            lin = reprojection(Rs[w], ps[w], Tbc.rotation().matrix(), Tbc.translation(), P[lm], *args,
                               want_jacobians=False, want_ext=self.ext)
            depth = lin.depth
            e = np.sqrt(((lin.r / self.sigma_n) ** 2).sum(1))
            if want_jac:
                Rj, pj, Tj, Pj = jac_at
                lj = reprojection(Rj[w], pj[w], Tj.rotation().matrix(), Tj.translation(), Pj[lm], *args,
                                  want_jacobians=True, want_ext=self.ext)
                lj.r = lin.r
                F = self.rows_from(lj, e, theta_free, ng)
        inl = e <= k
        cost = float(np.where(inl, 0.5 * e * e, k * e - 0.5 * k * k).sum())
        cost += BEHIND_CAMERA_COST * float(np.sum(depth < BEHIND_CAMERA_DEPTH_M))
        if not want_jac:
            return cost, None
        vis = VisionTerm.normal_equations(F, w, lm, nL, nW, ng, proj)
        vis["rows"] = (F, w, lm, nL)     # for the clock-step test (with_split_column)
        vis["proj"] = proj
        return cost, vis

    def _kernel_rows(self, ob, sel, Rs, ps, Tbc, theta, P, want_jac=True, theta_free=True):
        """(r, depth, e, F) of the observations sel by kernels.whitened_rows."""
        return whitened_rows(
            np.ascontiguousarray(Rs, dtype=np.float64), np.ascontiguousarray(ps, dtype=np.float64),
            np.asarray(ob["w"][sel], np.int64), np.ascontiguousarray(Tbc.rotation().matrix()),
            np.ascontiguousarray(Tbc.translation(), dtype=np.float64), np.ascontiguousarray(P, dtype=np.float64),
            np.asarray(ob["lm"][sel], np.int64), np.ascontiguousarray(ob["z"][sel], dtype=np.float64),
            np.ascontiguousarray(ob["v"][sel], dtype=np.float64),
            np.ascontiguousarray(ob["coeff"][sel], dtype=np.float64),
            np.ascontiguousarray(ob["s_lin"][sel], dtype=np.float64), np.asarray(theta, np.float64),
            float(self.sigma_n), float(self.huber), bool(want_jac), bool(theta_free), bool(self.ext))

    def rows_from(self, lin, e, theta_free: bool, ng: int) -> np.ndarray:
        """The whitened, Huber-weighted rows F = sqrt(weight)/sigma_n [J_pose | J_glob |
        J_point | r] (n, 2, 10 + ng) of a reprojection linearisation and its whitened error
        norms e: the definition the compiled kernels.whitened_rows follows."""
        k = self.huber
        wt = np.where(e <= k, 1.0, k / np.maximum(e, 1e-12))
        sw = np.sqrt(wt)[:, None, None] / self.sigma_n
        Jg = lin.J_theta if theta_free else np.zeros_like(lin.J_theta)
        if self.ext:
            Jg = np.concatenate([Jg, lin.J_ext], axis=2)
        n = e.shape[0]
        F = np.empty((n, 2, 10 + ng))
        F[:, :, :6] = lin.J_pose
        F[:, :, 6:6 + ng] = Jg
        F[:, :, 6 + ng:9 + ng] = lin.J_point
        F[:, :, 9 + ng] = lin.r
        F *= sw
        return F

    @staticmethod
    def normal_equations(F, w, lm, nL: int, nW: int, ng: int, proj=None) -> dict:
        """The vision blocks (see linearise) from the whitened rows F (n, 2, 10 + ng) =
        [J_pose | J_glob | J_point | r] of observations in keyframe order (slot w, landmark lm
        of nL). With proj (a FrameMap) w are frames (proj.nF of them, in time order) and the
        blocks are over proj.nW 6-dim blocks: each frame's pose Jacobian J becomes J M on
        each of its parts (a keyframe: its pose, M = I; a satellite: a's pose, c's pose and
        a's bias). One compiled pass over the observations (vio.estimator.kernels): the
        numpy form was a Python loop over frames and parts, 3-5 against 0.7-0.9 ms a window
        on 40 captured from a slalom (tests/test_satellites.py checks it against the dense
        chain rule)."""
        if proj is None:
            nF = nW
            blk = np.arange(nW, dtype=np.int64)[None]
            Ms = np.tile(np.eye(6), (1, nW, 1, 1))
            own = np.ones((1, nW), bool)
        else:
            nW, nF = proj.nW, proj.nF
            blk = np.stack([np.asarray(b, np.int64) for b, _ in proj.parts])
            Ms = np.ascontiguousarray(np.stack([M for _, M in proj.parts]), dtype=np.float64)
            own = np.zeros(blk.shape, bool)
            own[0] = ~proj.sat          # a keyframe's first part is its own pose (M = I)
        Bt, Hxx, gx, Hll, gl = mapped_normal_equations(
            np.ascontiguousarray(F, dtype=np.float64), np.asarray(w, np.int64), np.asarray(lm, np.int64),
            int(nL), int(ng), int(nW), int(nF), blk, Ms, own)
        vis = dict(Hll=Hll, gl=gl, Bt=Bt, Hxx=Hxx, gx=gx)
        if proj is not None and proj.nuisance is not None:
            vis["nuis"] = proj.nuisance_dims(ng)
        return vis

    @staticmethod
    def with_split_column(vis: dict, keep: np.ndarray, newest: np.ndarray, n_theta: int) -> dict:
        """The vision blocks of the observations `keep` of a linearisation (vis, from
        linearise over every observation) with one more global dim after the time parameters:
        a td change of the window slots `newest` (a mask over slots), whose Jacobian is td's
        own column on those slots' observations (the clock-step test, vio.estimator.steps).
        From the stored whitened rows: no new reprojection."""
        F, w, lm, _ = vis["rows"]
        proj = vis.get("proj")
        fnew = newest if proj is None else proj.frame_mask(newest)
        F, w = F[keep], w[keep]
        uniq, lm = np.unique(lm[keep], return_inverse=True)
        j = 6 + n_theta                                     # after [pose | theta]
        col = F[:, :, 6:7] * fnew[w][:, None, None]         # td's Jacobian on the newest slots
        F2 = np.concatenate([F[:, :, :j], col, F[:, :, j:]], axis=2)
        ng = F.shape[2] - 10
        return VisionTerm.normal_equations(F2, w, lm, uniq.size, newest.size, ng + 1, proj)

    @staticmethod
    def split_column_eliminated(vis: dict, keep: np.ndarray, newest: np.ndarray, n_theta: int):
        """eliminate_landmarks(with_split_column(vis, keep, newest, n_theta))[:2], the
        clock-step test's reduced vision system, from the Schur complement the linearisation
        already formed (vis["schur"] = (H, g, C = B Hll^-1, Hll^-1) over every landmark;
        without it, the direct way). The extra column's blocks are one pass over the rows
        and one product with C (not the (D+1)^2 x 3L elimination again: 8 % of a run); the
        landmarks with a row outside keep are swapped for their keep rows, each landmark's
        share of the Schur complement being its own."""
        if "schur" not in vis:
            return VisionTerm.eliminate_landmarks(VisionTerm.with_split_column(vis, keep, newest, n_theta))[:2]
        H, g = VisionTerm._split_column_full(vis, keep, newest, n_theta)
        if "nuis" not in vis:
            return H, g
        # the satellites' pose errors last (their dims come before the extra column's)
        x, sd, Lam = vis["nuis"]
        D1 = H.shape[0]
        return VisionTerm.eliminate_nuisance(H, g, (np.setdiff1d(np.arange(D1), sd), sd, Lam))[:2]

    @staticmethod
    def _split_column_full(vis: dict, keep: np.ndarray, newest: np.ndarray, n_theta: int):
        """split_column_eliminated from the stored complement, before the satellites' pose
        errors are eliminated."""
        F, w, lm, nL = vis["rows"]
        Hv, gv, C_, Hinv = vis["schur"]
        proj = vis.get("proj")
        ng = F.shape[2] - 10
        nW = newest.size
        nF = nW if proj is None else proj.nF
        D = Hv.shape[0]
        fnew = newest if proj is None else proj.frame_mask(newest)
        c = F[:, :, 6] * fnew[w][:, None]                   # td's whitened column, newest slots
        nb = nW if proj is None else proj.nW               # the vision's 6-dim blocks
        hx = np.empty(D)
        hp = np.einsum("nkj,nk->nj", F[:, :, :6], c)
        hpf = np.bincount((6 * w[:, None] + np.arange(6)).ravel(), weights=hp.ravel(), minlength=6 * nF)
        hx[:6 * nb] = hpf if proj is None else proj.vec(hpf)
        hx[6 * nb:] = np.einsum("nkj,nk->j", F[:, :, 6:6 + ng], c)
        bl_o = np.einsum("nkj,nk->nj", F[:, :, 6 + ng:9 + ng], c)
        bl = np.stack([np.bincount(lm, weights=bl_o[:, m], minlength=nL) for m in range(3)])   # (3, L)
        Hb = np.einsum("lij,jl->li", Hinv, bl)              # Hll^-1 b per landmark (L, 3)
        big = np.empty((D + 1, D + 1))
        big[:D, :D] = Hv
        big[D, :D] = big[:D, D] = hx - C_ @ bl.ravel()
        big[D, D] = float((c * c).sum() - (bl.T * Hb).sum())
        gbig = np.r_[gv, -float((c * F[:, :, 9 + ng]).sum()) - float((Hb * vis["gl"]).sum())]
        d_pos = 6 * nb + n_theta                            # [blocks, theta, delta, ext]
        perm = np.r_[0:d_pos, D, d_pos:D]
        H, g = big[np.ix_(perm, perm)], gbig[perm]
        if not keep.all():
            # landmarks with rows outside keep: their share from all rows out, from keep in
            aff = np.isin(lm, np.unique(lm[~keep]))
            for mask, sign in ((aff, -1.0), (aff & keep, 1.0)):
                if mask.any():
                    Hs, gs, _ = VisionTerm.eliminate_landmarks(VisionTerm.with_split_column(vis, mask, newest, n_theta),
                                                               nuisance=False)
                    H += sign * Hs
                    g += sign * gs
        return H, g

    @staticmethod
    def without_nuisance(vis: dict):
        """(Hxx, gx) over the dims that stay (the satellites' pose errors dropped: those
        observations taken with exact satellite poses); for the observations of kept
        landmarks, which are dense variables and not eliminated first."""
        if "nuis" not in vis:
            return vis["Hxx"], vis["gx"]
        x = vis["nuis"][0]
        return vis["Hxx"][np.ix_(x, x)], vis["gx"][x]

    @staticmethod
    def split_kept(vis: dict, kept: np.ndarray):
        """(the vision blocks of the landmarks to eliminate, the blocks (Hll, gl, Bt) of the
        kept ones): a kept landmark is a variable of the dense system (it is in the prior).
        With none kept, vis itself (no copy of the (D, 3, L) coupling block per linearisation)."""
        if not kept.any():
            return vis, (vis["Hll"][:0], vis["gl"][:0], vis["Bt"][:, :, :0])
        e = ~kept
        ve = dict(vis, Hll=vis["Hll"][e], gl=vis["gl"][e], Bt=vis["Bt"][:, :, e])
        # a kept landmark's coupling with the satellites' pose errors is left out (its
        # satellite observations as with exact poses: the nuisance is eliminated with the
        # other landmarks, not in the dense system)
        Bk = vis["Bt"][:, :, kept] if "nuis" not in vis else vis["Bt"][vis["nuis"][0]][:, :, kept]
        return ve, (vis["Hll"][kept], vis["gl"][kept], Bk)

    @staticmethod
    def add_kept(H: np.ndarray, g: np.ndarray, blocks, vidx: np.ndarray, lrows: np.ndarray):
        """Add the kept landmarks' vision blocks (split_kept) to the dense system (H, g):
        lrows (K, 3) are their rows, vidx the rows of the vision's pose/global dims."""
        Hll, gl, Bt3 = blocks
        if not lrows.shape[0]:
            return
        H[lrows[:, :, None], lrows[:, None, :]] += Hll        # rows distinct: no lost adds
        g[lrows] += gl
        lr = lrows.ravel()
        Bt = Bt3.transpose(0, 2, 1).reshape(Bt3.shape[0], -1)  # (D, 3K), landmark-major
        H[np.ix_(vidx, lr)] += Bt
        H[np.ix_(lr, vidx)] += Bt.T

    @staticmethod
    def damped_landmark_blocks(vis: dict, lam: float = 0.0, floor: float = 0.0) -> np.ndarray:
        """The landmark blocks with LM damping lam x their diagonal + floor (when lam > 0;
        window.landmark_damping_floor), and the ridge."""
        Hll = vis["Hll"] + LANDMARK_RIDGE * np.eye(3)[None]
        if lam:
            d = lam * np.einsum("lii->li", vis["Hll"]) + floor
            Hll = Hll + d[:, :, None] * np.eye(3)[None]
        return Hll

    @staticmethod
    def eliminate_landmarks(vis: dict, lam: float = 0.0, floor: float = 0.0, want_c: bool = False,
                            nuisance: bool = True):
        """Schur complement of the landmark blocks (damped by lam x their diagonal: the same
        damping back_substitute uses, so an LM step solves ONE damped system): the reduced
        (H, g) over the pose and global dims, and the landmark blocks' inverses (and with
        want_c, C = B Hll^-1 as a Coupling: C @ x for a component-major x of 3L). With
        satellites' pose errors (vis "nuis") these are eliminated next (eliminate_nuisance),
        unless not `nuisance`; the system before that is kept in vis["full"].

        By the blocks' Cholesky factors Hll = U U' (U lower, closed form per 3x3): with
        W = B U^-T, B Hll^-1 B' = W W', one symmetric rank-3L update (BLAS syrk) from a W of
        6 multiply-adds per (D, L) plane (C = B Hll^-1 took 9): measured 2.6 against 3.0 ms
        on a 121-dim, 600-landmark window (the syrk itself is no faster here than the
        general product); U^-1 and W in one compiled pass (kernels.chol_whiten). A block that
        is not positive definite after its ridge (roundoff on a point seen along one ray)
        takes the inverse-based way."""
        Hll = VisionTerm.damped_landmark_blocks(vis, lam, floor)
        Hinv = inv3(Hll)
        Bt3 = vis["Bt"]                                           # (D,3,L)
        D = Bt3.shape[0]
        ok, Li, W = (False, None, None) if "nuis" in vis else chol_whiten(
            np.ascontiguousarray(Bt3, dtype=np.float64), np.ascontiguousarray(Hll, dtype=np.float64))
        if not ok:
            Li = None
            C_ = VisionTerm._coupling_c(Bt3, Hinv)
            B2 = Bt3.reshape(D, -1)
            H, g = VisionTerm._reduced_by_c(vis, C_, B2)
            cpl = Coupling(C_, None)
        else:
            # W = B U^-T, Li = U^-1 (kernels.chol_whiten: one compiled pass)
            W = W.reshape(D, -1)
            # (W' is Fortran-ordered: syrk with trans computes W W' without a copy; upper half)
            if W.size:
                S = scipy.linalg.blas.dsyrk(1.0, W.T, trans=1, lower=0)
                H = minus_upper_symmetric(np.ascontiguousarray(vis["Hxx"]), S)
            else:                                   # (no landmark, or no dims: BLAS refuses)
                H = vis["Hxx"].copy()
            cpl = Coupling(W, Li)
            g = vis["gx"] - cpl @ vis["gl"].T.ravel()
        if "nuis" in vis and nuisance:
            vis["full"] = (H, g)
            H, g, aux = VisionTerm.eliminate_nuisance(H, g, vis["nuis"])
            vis.setdefault("nuis_aux", {})[_damping_key(lam, floor)] = aux
        return (H, g, Hinv, cpl) if want_c else (H, g, Hinv)

    @staticmethod
    def reduced_diagonal(vis: dict):
        """The diagonal of eliminate_landmarks(vis)'s H (undamped) without forming it:
        diag(Hxx) - the row sums of W^2 (W = B U^-T, kernels.chol_whiten), a fifth of the
        elimination's cost (its syrk is the rest). None where eliminate_landmarks takes
        another way (satellites' pose errors; a block not positive definite)."""
        if "nuis" in vis:
            return None
        Bt3 = vis["Bt"]
        ok, _, W = chol_whiten(np.ascontiguousarray(Bt3, dtype=np.float64),
                               np.ascontiguousarray(VisionTerm.damped_landmark_blocks(vis), dtype=np.float64))
        if not ok:
            return None
        W = W.reshape(Bt3.shape[0], -1)
        return np.diagonal(vis["Hxx"]) - np.einsum("ij,ij->i", W, W)

    @staticmethod
    def _coupling_c(Bt3, Hinv):
        """C = B Hinv landmark by landmark, (D, 3L) component-major: each component plane of
        C is three multiply-adds of contiguous (D, L) planes (einsum's generic loop, or a
        batched matmul over (L, D, 3) plus the transposes, were 3-5x slower)."""
        C_ = np.empty_like(Bt3)
        for m in range(3):
            C_[:, m] = Bt3[:, 0] * Hinv[:, 0, m] + Bt3[:, 1] * Hinv[:, 1, m] + Bt3[:, 2] * Hinv[:, 2, m]
        return C_.reshape(Bt3.shape[0], -1)

    @staticmethod
    def _reduced_by_c(vis, C_, B2):
        """(H, g) of the landmark elimination from C = B Hll^-1 (eliminate_landmarks' way
        with satellites' pose errors, and its fallback)."""
        D = B2.shape[0]
        if "nuis" not in vis:
            H = vis["Hxx"] - C_ @ B2.T
        else:
            # a satellite's pose error sees only its own frame's landmarks: its rows of B are
            # sparse (~100 of the window's landmarks), so their products are sparse ones
            # (dense, the (6 S)^2 x 3L product was most of a solve)
            x, sd, _ = vis["nuis"]
            Bs = scipy.sparse.csr_matrix(B2[sd])
            Cs = scipy.sparse.csr_matrix(C_[sd])
            H = np.empty((D, D))
            H[np.ix_(x, x)] = vis["Hxx"][np.ix_(x, x)] - C_[x] @ B2[x].T
            Hsx = vis["Hxx"][np.ix_(sd, x)] - Cs @ B2[x].T
            H[np.ix_(sd, x)] = Hsx
            H[np.ix_(x, sd)] = Hsx.T
            H[np.ix_(sd, sd)] = vis["Hxx"][np.ix_(sd, sd)] - (Cs @ Bs.T).toarray()
        return H, vis["gx"] - C_ @ vis["gl"].T.ravel()

    @staticmethod
    def eliminate_nuisance(H: np.ndarray, g: np.ndarray, nuis):
        """(H, g) over the dims x that stay, the satellites' pose errors s (prior information
        Lam, zero mean) eliminated: H_xx - H_xs (H_ss + Lam)^-1 H_sx; and (the factor of
        H_ss + Lam, H_sx, g_s) for their steps (back_substitute)."""
        x, sd, Lam = nuis
        cf = scipy.linalg.cho_factor(H[np.ix_(sd, sd)] + Lam, check_finite=False)
        Hsx = H[np.ix_(sd, x)]
        K = scipy.linalg.cho_solve(cf, np.column_stack([Hsx, g[sd]]), check_finite=False)
        Hx = H[np.ix_(x, x)] - Hsx.T @ K[:, :-1]
        gx = g[x] - Hsx.T @ K[:, -1]
        return 0.5 * (Hx + Hx.T), gx, (cf, Hsx, g[sd])

    @staticmethod
    def back_substitute(vis: dict, dx_vis: np.ndarray, lam: float = 0.0, floor: float = 0.0) -> np.ndarray:
        """Landmark steps for the pose/global step dx_vis: dP = Hll(lam)^-1 (gl - B' dx), with
        the landmark blocks damped exactly as the elimination damped them (eliminate_landmarks
        at the same lam), so that (dx, dP) solve one damped system. (Before, the elimination
        was undamped and only this was damped: two different systems, dP off by 0.55 relative
        at lambda = 1, tests/test_reference_gtsam.py. Not damping the landmarks at all instead
        let weakly observed depths jump: 30x the chi-square rejections on a figure-8.)"""
        Bt3 = vis["Bt"]
        if "nuis" in vis:
            # the satellites' pose errors' step first, from the same elimination
            key = _damping_key(lam, floor)
            if key not in vis.get("nuis_aux", {}):
                VisionTerm.eliminate_landmarks(vis, lam, floor)
            cf, Hsx, gs = vis["nuis_aux"][key]
            x, sd, _ = vis["nuis"]
            full = np.empty(Bt3.shape[0])
            full[x] = dx_vis
            full[sd] = scipy.linalg.cho_solve(cf, gs - Hsx @ dx_vis, check_finite=False)
            dx_vis = full
        rhs = vis["gl"] - (dx_vis @ Bt3.reshape(Bt3.shape[0], -1)).reshape(3, -1).T   # (L,3)
        Hinv = inv3(VisionTerm.damped_landmark_blocks(vis, lam, floor))
        return np.matmul(Hinv, rhs[:, :, None])[:, :, 0]

    # ------------------------------------------------------------------ residuals and gates
    def whitened_errors(self, ob, Rs, ps, Tbc, theta, P):
        """Per observation: the whitened squared reprojection error (2 dof), and the depth."""
        _, depth, e, _ = self._kernel_rows(ob, slice(None), Rs, ps, Tbc, theta, P, want_jac=False)
        return e * e, depth

    def frame_gates(self, ob, e2):
        """Per observation, the chi-square gate scaled by its frame's own residual spread
        (its median over CHI2_2DOF_MEDIAN, at least 1; a frame with a NaN error: 1). All
        frames' medians from one sort (a loop of np.median per frame was 3 % of a run)."""
        w = np.asarray(ob["w"])
        if not w.size:
            return np.zeros(e2.shape)
        if np.all(w[1:] >= w[:-1]):                 # frame order (build, subset): compiled
            return self.vc["chi2_gate"] * frame_spreads(w.astype(np.int64), np.ascontiguousarray(e2, dtype=np.float64),
                                                        CHI2_2DOF_MEDIAN)
        order = np.lexsort((e2, w))
        ws, es = w[order], e2[order]
        starts = np.flatnonzero(np.r_[True, ws[1:] != ws[:-1]])
        counts = np.diff(np.r_[starts, ws.size])
        med = 0.5 * (es[starts + (counts - 1) // 2] + es[starts + counts // 2])
        spread = med / CHI2_2DOF_MEDIAN
        spread = np.where(spread > 1.0, spread, 1.0)        # NaN -> 1, as max(1.0, nan)
        spread[np.add.reduceat(np.isnan(es), starts) > 0] = 1.0
        gate = np.empty(e2.shape)
        gate[order] = np.repeat(self.vc["chi2_gate"] * spread, counts)
        return gate

    def presolve_rejects(self, ob, e2, depth):
        """(bad, near): the observations rejected before the solve, and those of them at (or
        behind) the camera plane. Observations that cannot be right are rejected before the
        solve, not only after it (outliers), because one solve is enough for them to pull td:
        - a landmark at (or behind) the camera plane of a frame that sees it (a
          triangulation from a bad match, a step that went too far): its predicted image
          velocity - the td Jacobian - grows as 1/depth^2; one such observation (476,000
          px/s at 17 mm behind the camera, measured on a V1_01-like figure-8) gave td a
          0.1 ms sigma and a 14 ms jump in one frame;
        - gross mismatches: the newest frame's bad matches at its IMU-predicted pose (with
          30 % bad matches td jumped 15-25 ms for one frame and back at the next, again and
          again), and older frames' observations of a landmark re-triangulated since the
          last solve. Only gross ones (vision.presolve_gate_factor x the chi-square gate):
          the full gate at a predicted pose rejected 10 % of a clean slalom's observations.
          The gate scales with the frame's own residual spread, as the clock-step test's
          does (frame_inliers), so a frame whose observations are ALL shifted (a clock step,
          a poor prediction) keeps them."""
        near = depth < self.vc["min_depth_m"]
        gross = e2 > float(self.vc["presolve_gate_factor"]) * self.frame_gates(ob, e2)
        return near | gross, near

    def outliers(self, e2, depth) -> np.ndarray:
        """The observations to reject after a solve. The gate scales with the window's robust
        residual spread: a systematic model error, e.g. a wrong fixed td at speed, inflates
        every residual, and a fixed gate would then reject most of the good observations and
        let the IMU drift away - an outlier gate is for outliers."""
        scale = max(1.0, float(np.median(e2)) / CHI2_2DOF_MEDIAN) if e2.size else 1.0
        self.residual_scale = scale
        return (e2 > self.vc["chi2_gate"] * scale) | (depth < self.vc["min_depth_m"])

    def residual_rows(self, ob, sel, Rs, ps, Tbc, theta, P):
        """Final residuals of the observations sel (rows of 10 floats: t_cam, track, row-H/2,
        x, y, vx, vy, rx, ry, depth), for `vio diagnose`."""
        w = ob["w"][sel]
        lin = reprojection(Rs[w], ps[w], Tbc.rotation().matrix(), Tbc.translation(), P[ob["lm"][sel]],
                           ob["z"][sel], ob["v"][sel], ob["coeff"][sel], ob["s_lin"][sel], theta,
                           want_jacobians=False)
        return np.column_stack([ob["t_cam"][sel], ob["track_id"][sel], ob["row"][sel],
                                ob["z"][sel], ob["v"][sel], lin.r, lin.depth])


def _damping_key(lam: float, floor: float) -> tuple:
    """Which damped elimination a nuisance step belongs to (the floor acts only with lam)."""
    return (lam, floor if lam else 0.0)


def predicted_image_velocity(ws, P_w, Rs, ps, vw, om, Tbc):
    """Image velocity predicted by the state (body velocity vw, body rate om: gyro minus bias)
    at each keyframe instant: d/dt pi(P_c), P_b = R' (P_w - p), dP_b = -om x P_b - R' vw,
    P_c = R_bc' (P_b - p_bc). Free of pixel noise. (Compiled: kernels.image_velocity.)"""
    f64 = np.float64
    return image_velocity(np.asarray(ws, np.int64), np.ascontiguousarray(P_w, dtype=f64),
                          np.ascontiguousarray(Rs, dtype=f64), np.ascontiguousarray(ps, dtype=f64),
                          np.ascontiguousarray(vw, dtype=f64), np.ascontiguousarray(om, dtype=f64),
                          np.ascontiguousarray(Tbc.rotation().matrix()),
                          np.ascontiguousarray(Tbc.translation(), dtype=f64))


def measured_image_velocities(window: list):
    """Image velocity of each observation of the newest frames from the two nearest OTHER
    observations of its track: central (k-1, k+1) when both exist, else lagged (k-2, k-1) or
    leading (k+1, k+2). A difference that contains the observation's own pixel noise
    correlates with its residual and biases td (errors in variables): measured +1.75 ms on a
    0.7 px slalom with backward differences, ~0 with this rule."""
    n = len(window)
    if n < 2:
        return
    lo = max(0, n - 4)
    maps = [None] * n
    for k in range(lo, n):
        maps[k] = {t: i for i, t in enumerate(window[k].track_ids.tolist())}
    for k in range(max(lo, n - 3), n):
        kf = window[k]
        vel = np.zeros_like(kf.xy)

        def get(j, t):
            if lo <= j < n and t in maps[j]:
                return window[j].xy[maps[j][t]], window[j].t_cam
            return None
        for i, t in enumerate(kf.track_ids.tolist()):
            a, b = get(k - 1, t), get(k + 1, t)
            if a is None or b is None:
                if a is not None:
                    b, a = a, get(k - 2, t)
                elif b is not None:
                    a, b = b, get(k + 2, t)
                if a is None or b is None:
                    continue
            dt = b[1] - a[1]
            if dt != 0:
                vel[i] = (b[0] - a[0]) / dt
        kf.vel = vel


class Coupling(NamedTuple):
    """C = B Hll^-1 (the landmark coupling over the inverse landmark blocks) of an
    elimination, kept as W = B U^-T and Li = U^-1 (Hll = U U'): C = W Li, so C @ x is
    W @ (Li x per landmark); Li None: W is C itself. x: component-major, 3L."""
    W: np.ndarray
    Li: np.ndarray | None

    def __matmul__(self, x):
        if self.Li is None:
            return self.W @ x
        L = self.Li.shape[0]
        y = np.einsum("lmk,kl->ml", self.Li, np.asarray(x).reshape(3, L))
        return self.W @ y.ravel()
