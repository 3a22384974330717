"""The solver: Levenberg-Marquardt on the window (the iterations, one damped step of the
full system through its landmark-reduced form, the acceptance rule) and the marginal
covariance of a few variables.

Owns: the damping rule, its bounds and the stopping rules. Must not touch: anything
stateful (the state is opaque to it: the core passes how to linearise, cost and retract it,
and keeps lambda between frames)."""
from __future__ import annotations

import numpy as np
import scipy.linalg

from .vision import VisionTerm
from .window import STATE_DIM

# Levenberg-Marquardt damping kept within [LM_LAMBDA_MIN, LM_LAMBDA_MAX] between frames: the
# next frame starts from the last damping (few iterations a frame), but never so high that a
# frame's first step is a crawl, nor so low that the dense solve loses its ridge.
LM_LAMBDA_MIN = 1e-8
LM_LAMBDA_MAX = 1e-2
# floor of a diagonal entry when it is scaled by lambda (a variable with no information yet)
LM_DIAG_FLOOR = 1e-6
# tries per iteration (lambda x 10 after each rejected step)
LM_TRIES = 6
# a step is converged when it lowers the cost by less than this fraction; a step smaller
# than MIN_STEP in every coordinate ends the iterations
CONVERGED_REL_COST = 1e-4
MIN_STEP = 1e-7
# ridge of the marginal-covariance solve (the free block is positive definite in practice)
COV_RIDGE = 1e-12


def damped_step(H, g, vis, free, lam, vidx, N, H_nonvis=None, g_nonvis=None, landmark_floor=0.0, diag=None):
    """One Levenberg-Marquardt step of the full system (poses, globals and landmarks), every
    variable damped by lam times its diagonal: the landmark blocks by lam x diag(Hll) in both
    the elimination and the back-substitution, the pose/global block by lam x the diagonal of
    the undamped reduced system H (its scale: the information each state has after the
    landmarks; diag: that diagonal, when H itself was not formed), every landmark block also
    by landmark_floor (window.landmark_damping_floor). With (H_nonvis, g_nonvis), the
    non-vision part of H, the reduced system is rebuilt with damped landmarks (H may be None
    then); without, H is taken as it is (lam = 0: H_nonvis not needed).
    (None, None) when the damped system is not positive definite."""
    if lam and H_nonvis is not None:
        Hv, gv, _ = VisionTerm.eliminate_landmarks(vis, lam, landmark_floor)
        Hl, gl = H_nonvis.copy(), g_nonvis.copy()
        Hl[np.ix_(vidx, vidx)] += Hv
        gl[vidx] += gv
    else:
        Hl, gl = H, g
    d = np.diag(H) if diag is None else diag
    Hd = Hl + lam * np.diag(np.maximum(d, LM_DIAG_FLOOR))
    fi = np.nonzero(free)[0]
    try:
        cf = scipy.linalg.cho_factor(Hd[np.ix_(fi, fi)], check_finite=False)
    except np.linalg.LinAlgError:
        return None, None
    dx = np.zeros(N)
    dx[fi] = scipy.linalg.cho_solve(cf, gl[fi], check_finite=False)
    return dx, VisionTerm.back_substitute(vis, dx[vidx], lam if H_nonvis is not None else 0.0, landmark_floor)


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


class Linearised:
    """The window's normal equations at one linearisation point: the landmark-reduced (H, g),
    the vision blocks of the eliminated landmarks (for the back-substitution), the part
    without them (H_nonvis, g_nonvis: GTSAM factors + prior + the kept landmarks' vision),
    the cost there and the vision's share of it, and (H_factors, g_factors): GTSAM factors
    + prior alone (None: the same as H_nonvis). (H, g) may be left to finish() (-> (H, g)),
    formed when first read (the undamped landmark elimination: a step needs only diag, the
    diagonal of H)."""

    def __init__(self, H, g, vis: dict, H_nonvis, g_nonvis, cost: float, cost_vision: float,
                 H_factors=None, g_factors=None, finish=None, diag=None):
        self._H, self._g, self._finish = H, g, finish
        self.vis, self.H_nonvis, self.g_nonvis = vis, H_nonvis, g_nonvis
        self.cost, self.cost_vision = cost, cost_vision
        self.H_factors, self.g_factors = (H_nonvis, g_nonvis) if H_factors is None else (H_factors, g_factors)
        self.diag = np.diag(H) if diag is None else diag

    def form(self):
        """Form (H, g) now if they were left to finish()."""
        if self._H is None:
            self._H, self._g = self._finish()

    @property
    def H(self):
        self.form()
        return self._H

    @property
    def g(self):
        self.form()
        return self._g


def levenberg_marquardt(x, linearise, cost, retract, free, lam, max_iterations, vidx, N, landmark_floor=0.0):
    """Iterate: linearise(x, it, final) -> Linearised (final: no iteration follows this
    one whatever its step does); up to LM_TRIES damped steps (lambda x 10 after
    each rejected one, / 10 after an accepted one); a step is accepted when cost(retract(x,
    dx, dP)) does not exceed the linearised cost. Stops when no step is accepted, when the
    cost decrease is below CONVERGED_REL_COST, when the step is below MIN_STEP, or after
    max_iterations(x) linearisations (asked before each: more while td still moves).
    landmark_floor: added to every landmark block's damping (damped_step).
    free: the variables the step may move (linearise may change it at iteration 0: the td
    gate). Returns (x, lambda clamped to [LM_LAMBDA_MIN, LM_LAMBDA_MAX], the last
    Linearised, the number of linearisations, the number of refused tries)."""
    last, it, refused = None, 0, 0
    while True:
        n_max = max_iterations(x)
        if it >= n_max:
            break
        lin = linearise(x, it, it + 1 >= n_max)
        it += 1
        last = lin
        accepted = converged = False
        for _ in range(LM_TRIES):
            # (the undamped reduced system only when it is the one solved: lam = 0)
            H, g = (lin.H, lin.g) if not lam else (None, None)
            dx, dP = damped_step(H, g, lin.vis, free, lam, vidx, N, lin.H_nonvis, lin.g_nonvis,
                                 landmark_floor, diag=lin.diag)
            if dx is None:
                lam *= 10
                refused += 1
                continue
            x_new = retract(x, dx, dP)
            cost1 = cost(x_new)
            if cost1 <= lin.cost:
                x = x_new
                lam = max(lam / 10, LM_LAMBDA_MIN)
                accepted = True
                converged = (lin.cost - cost1) < CONVERGED_REL_COST * max(lin.cost, 1.0)
                break
            lam *= 10
            refused += 1
        if not accepted or converged or np.abs(dx).max() < MIN_STEP:
            break
    return x, min(max(lam, LM_LAMBDA_MIN), LM_LAMBDA_MAX), last, it, refused


def newest_marginals(H, free, th0: int, n_theta: int, ext: bool, with_theta: bool, with_velocity: bool):
    """Marginal covariances from the window's information H (free variables only) of: the
    newest pose (GTSAM tangent [rot, trans], body frame; rows th0-15 .. th0-9), the time
    parameters (rows th0.., when with_theta), the extrinsic (when a free state) and the
    newest velocity (when with_velocity and free), and 'state', the joint block of the
    newest state [pose, velocity, bias] (rows th0-15 .. th0, when all free: what an IMU
    propagation from it starts from). Returns a dict of those blocks (None when not asked,
    not free or when H cannot be factored; 'pose' is NaN then) and 'cov', the whole block of
    what was asked."""
    st_idx = list(range(th0 - STATE_DIM, th0))
    st_free = all(free[i] for i in st_idx)
    want = list(st_idx) if st_free else list(range(th0 - STATE_DIM, th0 - STATE_DIM + 6))
    n_base = len(want)
    if with_theta:
        want += list(range(th0, th0 + n_theta))
    n_th = len(want) - n_base
    ext_idx = [th0 + n_theta + j for j in range(6)] if ext else []
    n_ext = 6 if ext_idx and all(free[i] for i in ext_idx) else 0
    if n_ext:
        want += ext_idx
    vel_idx = list(range(th0 - 9, th0 - 6))
    watch_v = with_velocity and all(free[i] for i in vel_idx)
    if watch_v and not st_free:
        want += vel_idx                  # (in the joint state block otherwise)
    C_ = marginal_cov(H, free, want)
    out = {"cov": C_, "pose": np.full((6, 6), np.nan), "theta": None, "ext": None, "vel": None,
           "state": None}
    if C_ is None:
        return out
    out["pose"] = C_[:6, :6]
    if st_free:
        out["state"] = C_[:STATE_DIM, :STATE_DIM]
    if with_theta:
        out["theta"] = C_[n_base:n_base + n_th, n_base:n_base + n_th]
    if n_ext:
        out["ext"] = C_[n_base + n_th:n_base + n_th + 6, n_base + n_th:n_base + n_th + 6]
    if watch_v:
        out["vel"] = C_[6:9, 6:9] if st_free else C_[-3:, -3:]
    return out
