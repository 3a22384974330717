"""The solver: one damped Gauss-Newton (Levenberg-Marquardt) step of the window's reduced
system and the marginal covariance of a few variables.

Owns: the damping rule and its bounds. Must not touch: anything stateful (pure functions:
the core runs the iterations, accepts or rejects steps and keeps lambda between frames)."""
from __future__ import annotations

import numpy as np
import scipy.linalg

from .vision import VisionTerm

# Levenberg-Marquardt damping kept within [LM_LAMBDA_MIN, LM_LAMBDA_MAX] between frames: the
# next frame starts from the last damping (few iterations a frame), but never so high that a
# frame's first step is a crawl, nor so low that the dense solve loses its ridge.
LM_LAMBDA_MIN = 1e-8
LM_LAMBDA_MAX = 1e-2
# floor of a diagonal entry when it is scaled by lambda (a variable with no information yet)
LM_DIAG_FLOOR = 1e-6
# tries per iteration (lambda x 10 after each rejected step)
LM_TRIES = 6
# ridge of the marginal-covariance solve (the free block is positive definite in practice)
COV_RIDGE = 1e-12


def damped_step(H, g, vis, free, lam, vidx, N, H_nonvis=None, g_nonvis=None):
    """One Levenberg-Marquardt step of the full system (poses, globals and landmarks), every
    variable damped by lam times its diagonal: the landmark blocks by lam x diag(Hll) in both
    the elimination and the back-substitution, the pose/global block by lam x the diagonal of
    the undamped reduced system H (its scale: the information each state has after the
    landmarks). With (H_nonvis, g_nonvis), the non-vision part of H, the reduced system is
    rebuilt with damped landmarks; without, H is taken as it is (lam = 0: H_nonvis not needed).
    (None, None) when the damped system is not positive definite."""
    if lam and H_nonvis is not None:
        Hv, gv, _ = VisionTerm.eliminate_landmarks(vis, lam)
        Hl, gl = H_nonvis.copy(), g_nonvis.copy()
        Hl[np.ix_(vidx, vidx)] += Hv
        gl[vidx] += gv
    else:
        Hl, gl = H, g
    Hd = Hl + lam * np.diag(np.maximum(np.diag(H), LM_DIAG_FLOOR))
    fi = np.nonzero(free)[0]
    try:
        cf = scipy.linalg.cho_factor(Hd[np.ix_(fi, fi)], check_finite=False)
    except np.linalg.LinAlgError:
        return None, None
    dx = np.zeros(N)
    dx[fi] = scipy.linalg.cho_solve(cf, gl[fi], check_finite=False)
    return dx, VisionTerm.back_substitute(vis, dx[vidx], lam if H_nonvis is not None else 0.0)


def marginal_cov(H, free, want_rows):
    """The covariance block of the variables want_rows (rows of H, all free) from the
    information H restricted to the free variables; None when it cannot be factored."""
    fi = np.nonzero(free)[0]
    pos = {int(k): i for i, k in enumerate(fi)}
    want = [pos[i] for i in want_rows]
    try:
        Hfree = H[np.ix_(fi, fi)] + COV_RIDGE * np.eye(fi.size)
        E = np.zeros((fi.size, len(want)))
        E[want, np.arange(len(want))] = 1.0
        cols = scipy.linalg.cho_solve(scipy.linalg.cho_factor(Hfree, check_finite=False), E, check_finite=False)
        return cols[want]
    except (np.linalg.LinAlgError, ValueError):
        return None
