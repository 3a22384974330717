"""Reference test of the estimator's core against plain GTSAM (issue 13, item 2).

The same small window (4 keyframes of an accelerating, rotating motion, 20 landmarks each
seen by 3-4 keyframes, td = -12 ms, given image velocities) is built once through the
project's Estimator and once as a gtsam.NonlinearFactorGraph with the same variables:
the Estimator's own GTSAM factors (CombinedImuFactors, priors) plus one gtsam.CustomFactor
per observation for the td-aware reprojection, with landmarks as Point3 variables L(j) and
theta as a Vector variable T(0). The reprojection residual is written from its
definition, not from vio.factors.reprojection's code, and its Jacobians are central
differences on GTSAM's manifolds. Checked: (1) the landmark-reduced normal equations,
(2) the Gauss-Newton step, (3) td's marginal sigma, (4) the marginalisation prior.

Comparisons are scale free: a matrix in correlation form (D^-1/2 H D^-1/2, D the
reference's diagonal: entries are fractions of the diagonal), vectors in D^-1/2 units
relative to their largest entry. The diagonal spans ~1e10 (bias random walk) to ~1e6, its
weakest directions have eigenvalues ~3: an element-wise rtol would test the rounding of
small entries, not the assembly.

Failure injections tried (each failed at least one test, then restored): the td term's sign
in the residual or its Jacobian, a landmark ridge of 1e2, the Schur term x 0.999, a damped
landmark block in the back-substitution at lambda 0, the GTSAM factors' g sign, the global
priors or the vision's theta column left out of the marginalisation, the chunks of keyframe
1 consumed too, MARG_RIDGE 1e-1, COV_RIDGE 1e-3; TD_SIGMA_RIDGE 0 makes the xfail XPASS."""
import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, L, T, V, X

import vio.estimator.solver as solver_mod
from vio.configs.loader import load_config
from vio.datasets.types import ImuCalib
from vio.estimator import Estimator
from vio.estimator.landmarks import ACTIVE
from vio.estimator.timemodel import window_td_sigma
from vio.factors.imu import ImuBuffer

TD_TRUE, TD_INIT, TD_LIN = -0.012, -0.010, -0.011   # t_imu = t_cam + td; true, cut, linearised
FOCAL, PX_NOISE = 460.0, 0.2
T_CAM = [0.10, 0.20, 0.30, 0.40]
N_LMK, N_LATE = 20, 6                   # the last N_LATE landmarks are first seen by keyframe 1
NS = 15 * len(T_CAM) + 1                # the estimator's state rows: 4 x [pose 6, vel 3, bias 6], td
GRAV = np.array([0.0, 0.0, -9.81])
R_BC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])   # camera z = body x
T_BC = gtsam.Pose3(gtsam.Rot3(R_BC), np.array([0.05, -0.02, 0.01]))
CFG = {"vision": {"huber_px": 1e9, "velocity": "measured"},   # least squares; kf.vel as given
       "window": {"max_iterations": 1, "max_iterations_td_moving": 1, "lm_lambda0": 0.0,
                  "kf_parallax_px": 0.0},
       "td": {"recut_threshold_ms": 1e6, "detect_steps": False}}


def rot(t):
    y, p, r = 1.2 * t + 0.3 * np.sin(3 * t), 0.25 * np.sin(4 * t), 0.2 * np.sin(3.3 * t)
    return gtsam.Rot3.Ypr(y, p, r)


def pos(t):
    return np.array([1.2 * t + 0.3 * np.sin(3 * t), 0.6 * np.sin(3 * t), 0.2 * np.cos(4 * t)])


def vel(t, h=1e-5):
    return (pos(t + h) - pos(t - h)) / (2 * h)


def acc(t, h=1e-4):
    return (pos(t + h) - 2 * pos(t) + pos(t - h)) / h ** 2


def omega_b(t, h=1e-5):
    return gtsam.Rot3.Logmap(rot(t - h).between(rot(t + h))) / (2 * h)


def project(R, p, Pw):
    """Normalised image coordinates of world point Pw seen from body pose (R, p)."""
    Pc = gtsam.Pose3(R, p).compose(T_BC).transformTo(Pw)
    return Pc[:2] / Pc[2]


def simulate():
    rng = np.random.default_rng(7)
    ti = np.arange(-0.2, 0.8, 0.005)
    gyro = np.array([omega_b(t) for t in ti])
    accel = np.array([rot(t).unrotate(acc(t) - GRAV) for t in ti])
    cam = gtsam.Pose3(rot(0.25), pos(0.25)).compose(T_BC)       # points in front of the middle camera
    pts = np.array([cam.transformFrom(d * np.r_[rng.uniform(-0.4, 0.4, 2), 1.0]) for d in rng.uniform(3, 6, N_LMK)])
    frames = []
    for k, tc in enumerate(T_CAM):
        ids = [j for j in range(N_LMK) if (j < N_LMK - N_LATE and not (j % 5 == 0 and k == 2))
               or (j >= N_LMK - N_LATE and k >= 1)]
        t = tc + TD_TRUE                 # the instant the image was taken, IMU clock
        z = np.array([project(rot(t), pos(t), pts[j]) for j in ids]) + rng.normal(0, PX_NOISE / FOCAL, (len(ids), 2))
        h = 1e-5
        v = np.array([(project(rot(t + h), pos(t + h), pts[j]) - project(rot(t - h), pos(t - h), pts[j])) / (2 * h)
                      for j in ids])
        frames.append((tc, np.array(ids), z, v))
    return ImuBuffer(ti, gyro, accel), pts, frames, rng


def build(kept_landmarks=0, kept_sigma_rel=1.0, fej=False):
    """The estimator's window, through its public construction path (as vio.pipeline)."""
    imu, pts, frames, rng = simulate()
    cfg = load_config(CFG, {"window": {"kept_landmarks": kept_landmarks,
                                       "kept_max_sigma_rel": kept_sigma_rel, "fej": fej}})
    est = Estimator(cfg, imu, ImuCalib(), T_BC.matrix(), FOCAL, [], False, TD_INIT, "online")
    kfs = []
    for k, (tc, ids, z, v) in enumerate(frames):
        kf = est.make_keyframe(tc, 0.0, ids, z, v, np.zeros(len(ids)))
        if k == 0:
            ts = kf.t_state
            est.initialise(kf, rot(ts).matrix(), pos(ts), vel(ts), np.zeros(3), np.zeros(3), moving=True)
        else:
            est.add_keyframe(kf, static=False)
        kfs.append(kf)
    for kf, (_, _, _, v) in zip(kfs, frames):
        kf.vel = v.copy()                # the given image velocities (not finite differences)
        assert kf.s_lin == TD_INIT
    # td off the instants the states were cut at (no re-cut, see CFG): the td shift
    # (td - s_lin) v enters the residuals at the linearisation point
    est.values.update(T(0), np.array([TD_LIN]))
    for kf in kfs[1:]:                   # states off the IMU prediction: nonzero IMU residuals
        est.values.update(V(kf.id), est.values.atVector(V(kf.id)) + rng.normal(0, 0.02, 3))
    for j in range(N_LMK):               # landmarks set directly, 2 cm off the truth, active
        c = est.lmk.track_chunk[j]
        est.lmk.P[c] = pts[j] + rng.normal(0, 0.02, 3)
        est.lmk.state[c] = ACTIVE
        est.lmk.has_init[c] = True
    obs = [(kf.id, int(j), kf.xy[i].copy(), kf.vel[i].copy(), kf.s_lin)
           for kf in kfs for i, j in enumerate(kf.track_ids)]
    return est, obs


def vision_factor(kid, j, z, v, s_lin, noise):
    """The td-aware reprojection from its DEFINITION (not vio.factors.reprojection's code):
    state X(kid) is the body pose at t_cam + s_lin; the image was taken at t_cam + td
    (t_imu = t_cam + td), i.e. (td - s_lin) after the state instant, so at the state instant
    the feature, moving at image velocity v, was at z_state = z - (td - s_lin) v.
    residual = pi(T_bc^-1 T_wb^-1 P_w) - z_state, whitened by sigma_px / focal. (The brief's
    "z(td) = z + (c.theta - s_lin) v" is this with v the velocity of the correction, -v, as
    reprojection.py's docstring says.) Jacobians: central differences on GTSAM's retract."""
    def r(pose, P, th):
        Pc = pose.compose(T_BC).transformTo(P)
        return Pc[:2] / Pc[2] - (z - (th[0] - s_lin) * v)

    def err(this, vals, H):
        pose, P, th = vals.atPose3(X(kid)), vals.atPoint3(L(j)), np.asarray(vals.atVector(T(0)))
        if H is not None:
            h, E6, E3 = 1e-6, np.eye(6), np.eye(3)
            H[0] = np.column_stack([(r(pose.retract(h * E6[k]), P, th) - r(pose.retract(-h * E6[k]), P, th)) / (2 * h)
                                    for k in range(6)])
            H[1] = np.column_stack([(r(pose, P + h * E3[k], th) - r(pose, P - h * E3[k], th)) / (2 * h)
                                    for k in range(3)])
            H[2] = ((r(pose, P, th + h) - r(pose, P, th - h)) / (2 * h))[:, None]
        return r(pose, P, th)
    return gtsam.CustomFactor(noise, [X(kid), L(j), T(0)], err)


def reference(est, obs, P_of, factors, lmks, values):
    """The gtsam graph (factors: the Estimator's GTSAM factor objects; vision of the
    landmarks lmks) and its values: window states from `values`, L(j) = P_of(j)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(2, est.cfg["vision"]["pixel_sigma_px"] / FOCAL)
    graph = gtsam.NonlinearFactorGraph()
    for f in factors:
        graph.add(f)
    for kid, j, z, v, s_lin in obs:
        if j in lmks:
            graph.add(vision_factor(kid, j, z, v, s_lin, noise))
    vals = gtsam.Values(values)
    for j in lmks:
        vals.insert(L(j), P_of(j))
    return graph, vals


def ordering(keys):
    order = gtsam.Ordering()
    for k in keys:
        order.push_back(k)
    return order


def state_keys(ids):
    return [k for i in ids for k in (X(i), V(i), B(i))] + [T(0)]


def dense(gfg, keys, dims):
    """gtsam's Hessian (Lambda, eta = A'b = -J'r) of a linear graph, in the order keys."""
    Lam, eta = gfg.hessian(ordering(keys))
    assert Lam.shape[0] == sum(dims)
    return Lam, eta


def mat_err(A, R):
    d = np.sqrt(np.where(np.diag(R) > 0, np.diag(R), 1.0))
    return float(np.abs((A - R) / np.outer(d, d)).max())


def vec_err(x, xr, R, power=-0.5):
    """max |D^power (x - xr)| / max |D^power xr|: g with power -1/2, a step with +1/2."""
    d = np.diag(R)
    s = np.where(d > 0, d, 1.0) ** power
    return float(np.abs(s * (x - xr)).max() / np.abs(s * xr).max())


def optimise_spied(est):
    """est.optimise(), and the arguments and result of each damped_step call in it."""
    calls = []
    orig = solver_mod.damped_step

    def spy(H, g, vis, free, lam, vidx, N, H_nonvis=None, g_nonvis=None, landmark_floor=0.0, diag=None):
        out = orig(H, g, vis, free, lam, vidx, N, H_nonvis, g_nonvis, landmark_floor, diag)
        calls.append(dict(H=H.copy(), g=g.copy(), vis=vis, free=free.copy(), lam=lam, vidx=vidx, N=N,
                          H_nonvis=H_nonvis.copy(), g_nonvis=g_nonvis.copy(), dx=out[0], dP=out[1]))
        return out
    solver_mod.damped_step = spy
    try:
        res = est.optimise()
    finally:
        solver_mod.damped_step = orig
    return res, calls


def solved(kept_landmarks=0, kept_sigma_rel=1.0, fej=False):
    """The window built, and optimise() run once (one Gauss-Newton iteration, see CFG) with
    its reduced system captured at the damped_step call."""
    est, obs = build(kept_landmarks, kept_sigma_rel, fej)
    values0 = gtsam.Values(est.values)
    chunk = {j: est.lmk.track_chunk[j] for j in range(N_LMK)}
    P0 = {j: est.lmk.P[c].copy() for j, c in chunk.items()}
    factors0 = [(f, tag) for f, _, tag in est.factors.items]
    res, calls = optimise_spied(est)
    graph, vals = reference(est, obs, P0.__getitem__, [f for f, _ in factors0], set(range(N_LMK)), values0)
    alone, _ = reference(est, obs, P0.__getitem__, [f for f, tag in factors0 if tag != "theta_prior"],
                         set(range(N_LMK)), values0)
    return dict(est=est, obs=obs, chunk=chunk, res=res, call=calls[0], graph=graph, vals=vals,
                alone=alone, factors0=[f for f, _ in factors0])


@pytest.fixture(scope="module")
def run():
    return solved()


def full_system(run):
    keys = state_keys(range(4)) + [L(j) for j in range(N_LMK)]
    dims = [6, 3, 6] * 4 + [1] + [3] * N_LMK
    return dense(run["graph"].linearize(run["vals"]), keys, dims)


def test_the_window_is_the_intended_one(run):
    est, res, call = run["est"], run["res"], run["call"]
    assert len(est.window) == 4 and len(run["obs"]) >= 3 * N_LMK
    assert res.status == "estimating" and call["free"].all() and call["lam"] == 0.0
    assert est.counters.obs_rejected_chi2 == 0 and est.counters.obs_rejected_depth == 0
    assert np.linalg.norm(acc(0.25)) > 0.5 and np.linalg.norm(omega_b(0.25)) > 0.3


def test_reduced_normal_equations_equal_gtsam_with_landmarks_eliminated(run):
    Lam, eta = full_system(run)
    n = NS
    Hll_inv = np.linalg.inv(Lam[n:, n:])
    Hr = Lam[:n, :n] - Lam[:n, n:] @ Hll_inv @ Lam[n:, :n]
    gr = eta[:n] - Lam[:n, n:] @ Hll_inv @ eta[n:]
    H, g = run["call"]["H"], run["call"]["g"]
    eh, eg = mat_err(H, Hr), vec_err(g, gr, Hr)
    print(f"reduced H err {eh:.2e}, g err {eg:.2e}")
    assert eh < 1e-6 and eg < 1e-6
    # the td row/column on its own (the vision is the only td-pose coupling)
    assert vec_err(H[n - 1], Hr[n - 1], Hr, power=0.0) < 1e-6


def test_reduced_diagonal_without_the_elimination_equals_gtsam(run):
    # a step between the first and the last linearisation needs only the diagonal of the
    # reduced system (its damping scale): VisionTerm.reduced_diagonal forms it without the
    # elimination; it must be the diagonal of GTSAM's reduced system and of the one formed
    from vio.estimator.vision import VisionTerm
    Lam, _ = full_system(run)
    n = NS
    Hr = Lam[:n, :n] - Lam[:n, n:] @ np.linalg.inv(Lam[n:, n:]) @ Lam[n:, :n]
    c = run["call"]
    d = c["H_nonvis"].diagonal().copy()
    d[c["vidx"]] += VisionTerm.reduced_diagonal(c["vis"])
    assert np.abs(d - np.diag(Hr)).max() < 1e-6 * np.abs(np.diag(Hr)).max()
    np.testing.assert_allclose(d, np.diag(c["H"]), rtol=1e-12, atol=1e-12 * np.abs(d).max())


def test_gauss_newton_step_equals_dense_solve_of_gtsam_system(run):
    Lam, eta = full_system(run)
    sol = np.linalg.solve(Lam, eta)
    n = NS
    call, est = run["call"], run["est"]
    ex = vec_err(call["dx"], sol[:n], Lam[:n, :n], power=0.5)
    order = np.argsort([run["chunk"][j] for j in range(N_LMK)])     # the estimator's landmark order
    dl_ref = sol[n:].reshape(-1, 3)[order]
    el = float(np.abs(call["dP"] - dl_ref).max() / np.abs(dl_ref).max())
    # and GTSAM's own elimination agrees with the dense solve
    vv = run["graph"].linearize(run["vals"]).optimize()
    assert abs(vv.at(T(0))[0] - sol[n - 1]) < 1e-6 * abs(sol[n - 1])
    # the step taken by optimise() (lambda0 = 0, one iteration) is that step, retracted
    step = run["vals"].retract(vv)
    ev = max(float(np.abs(step.atPose3(X(i)).localCoordinates(est.values.atPose3(X(i)))).max()) for i in range(4))
    print(f"step err (D^1/2 units) {ex:.2e}, landmark step {el:.2e}, pose after optimise {ev:.2e} (step td "
          f"{sol[n - 1] * 1e3:.3f} ms)")
    assert ex < 1e-6 and el < 1e-6
    assert ev < 1e-9 and abs(est.theta()[0] - step.atVector(T(0))[0]) < 1e-9


def td_sigmas(run):
    """td's marginal sigma: (gtsam.Marginals on the graph, the same without the theta prior,
    the dense inverse of gtsam's Hessian)."""
    marg = lambda graph: float(np.sqrt(gtsam.Marginals(graph, run["vals"]).marginalCovariance(T(0))[0, 0]))
    assert run["alone"].size() == run["graph"].size() - 1
    return marg(run["graph"]), marg(run["alone"]), float(np.sqrt(np.linalg.inv(full_system(run)[0])[NS - 1, NS - 1]))


def test_td_marginal_sigma_equals_gtsam_marginals(run):
    sig_ref, sig_alone, sig_dense = td_sigmas(run)
    res = run["res"]
    e = max(abs(sig_dense / sig_ref - 1), abs(res.sigma / sig_ref - 1))
    print(f"td sigma {sig_ref * 1e3:.4f} ms (window alone {sig_alone * 1e3:.4f} ms): rel err {e:.2e}")
    assert e < 1e-6                           # StepResult.sigma: solver.marginal_cov of the full H
    assert sig_alone > sig_ref * (1 + 1e-3)   # the prior's td information was removed for the gate
    # window_td_sigma (on the full H and as the gate's sigma_win, from StepResult.excitation)
    # carries a ridge of 1e-10 x the MEAN diagonal, dominated by the bias random-walk entries
    # (~1e10): an absolute 0.8 on every diagonal, against ~3.5 for the weakest (velocity)
    # direction. Measured 1.9 % low here; bounded loosely, exact equality is the xfail below.
    for s_est, s_ref in ((window_td_sigma(run["call"]["H"], NS - 1, 1), sig_ref),
                         (run["est"].tm.gate_sigma / np.sqrt(res.excitation), sig_alone)):
        assert abs(s_est / s_ref - 1) < 0.05


def test_window_td_sigma_is_the_exact_marginal(run):
    sig_ref, sig_alone, _ = td_sigmas(run)
    res = run["res"]
    assert abs(window_td_sigma(run["call"]["H"], NS - 1, 1) / sig_ref - 1) < 1e-6
    assert abs(run["est"].tm.gate_sigma / np.sqrt(res.excitation) / sig_alone - 1) < 1e-6


def test_damped_step_solves_one_damped_system(run):
    # At nonzero damping (lambda = LM_LAMBDA_MAX = 1e-2 and 1, reached after rejected tries)
    # the step (dx, dP) is the exact solution of ONE system: the full Gauss-Newton system with
    # its pose/global block damped by lam x diag(reduced H) and every landmark block by
    # lam x diag(Hll) + the floor. (Before the fix the elimination used undamped
    # landmark blocks and only the back-substitution damped them: dx off by 5e-4, dP by 2e-3 relative at 1e-2, 5e-2
    # and 0.55 at lambda = 1.)
    from vio.estimator.solver import LM_DIAG_FLOOR, LM_LAMBDA_MAX, LM_LAMBDA_MIN, damped_step
    floor = 1e-2                              # window.landmark_damping_floor
    c, n = run["call"], NS
    Lam, eta = full_system(run)
    order = np.argsort([run["chunk"][j] for j in range(N_LMK)])
    perm = np.r_[np.arange(n), n + (3 * order[:, None] + np.arange(3)).ravel()]
    Lam, eta = Lam[np.ix_(perm, perm)], eta[perm]
    for lam in (LM_LAMBDA_MIN, LM_LAMBDA_MAX, 1.0):
        D = np.r_[lam * np.maximum(np.diag(c["H"]), LM_DIAG_FLOOR), lam * np.diag(Lam)[n:] + floor]
        ref = np.linalg.solve(Lam + np.diag(D), eta)
        dx, dP = damped_step(c["H"], c["g"], c["vis"], c["free"], lam, c["vidx"], c["N"],
                             c["H_nonvis"], c["g_nonvis"], floor)
        assert vec_err(dx, ref[:n], Lam[:n, :n], power=0.5) < 1e-6
        assert np.abs(dP.ravel() - ref[n:]).max() < 1e-6 * np.abs(ref[n:]).max()


def test_marginalisation_prior_equals_gtsam_elimination():
    run = solved()                            # its own window: marginalising changes it
    est = run["est"]
    kf0 = est.window[0].id
    values1 = gtsam.Values(est.values)        # after optimise's step: the marginalisation point
    chunk = run["chunk"]
    anchored = {j for j, c in chunk.items() if est.lmk.first[c] == kf0}
    assert len(anchored) == N_LMK - N_LATE
    # the factors marginalise_oldest takes, from its definition: those on keyframe 0 (its
    # IMU factor, its priors) and the global ones (theta prior), plus the vision of the
    # chunks keyframe 0 anchors (every observation of them, in every keyframe)
    sel = [f for f, kids, _ in est.factors.items if kf0 in kids or not kids]
    assert len(sel) == 5
    P1 = {j: est.lmk.P[chunk[j]].copy() for j in anchored}
    graph, vals = reference(est, run["obs"], P1.__getitem__, sel, anchored, values1)
    est.marginalise_oldest()
    pr = est.prior
    keep = state_keys([1, 2, 3])
    assert list(pr.keys) == keep and list(pr.dims) == [6, 3, 6] * 3 + [1]
    elim = ordering([X(kf0), V(kf0), B(kf0)] + [L(j) for j in sorted(anchored)])
    _, rest = graph.linearize(vals).eliminatePartialSequential(elim)
    eh, eg, present = prior_errors(pr, rest, keep)
    print(f"prior H err {eh:.2e}, g err {eg:.2e} over {len(present)} keys")
    assert eh < 1e-6 and eg < 1e-6
    assert {keep[i] for i in present} == {X(1), V(1), B(1), X(2), X(3), T(0)}


def prior_errors(pr, rest, ref_keys):
    """The prior pr against the factors GTSAM's elimination left (rest); ref_keys[i] is the
    reference's key for the prior's i-th key. Returns (H error, g error, the indices of the
    prior's keys that rest has: the others must be zero in pr too)."""
    present = [i for i, key in enumerate(ref_keys) if rest.keys().count(key)]
    Hs, gs = dense(rest, [ref_keys[i] for i in present], [pr.dims[i] for i in present])
    idx = np.concatenate([np.arange(pr.offset(pr.keys[i]), pr.offset(pr.keys[i]) + pr.dims[i])
                          for i in present])
    Hr = np.zeros_like(pr.H)
    gr = np.zeros_like(pr.g)
    Hr[np.ix_(idx, idx)] = Hs
    gr[idx] = gs
    return mat_err(pr.H, Hr), vec_err(pr.g, gr, Hr), present


# ---------------------------------------------------------------- kept landmarks
N_KEPT = 3


def kept_marginalised():
    """A window with window.kept_landmarks = N_KEPT, optimised once and marginalised once:
    the tracks keyframe 0 anchors that the newest keyframe still sees are candidates, the
    N_KEPT most observed are kept (their points become variables of the prior)."""
    run = solved(N_KEPT)
    est = run["est"]
    kf0 = est.window[0].id
    values1 = gtsam.Values(est.values)
    chunk = run["chunk"]
    anchored = {j for j, c in chunk.items() if est.lmk.first[c] == kf0}
    P1 = {j: est.lmk.P[c].copy() for j, c in chunk.items()}
    sel = [f for f, kids, _ in est.factors.items if kf0 in kids or not kids]
    est.marginalise_oldest()
    kept = {int(est.lmk.kept_key[c]): j for j, c in chunk.items() if est.lmk.kept_key[c] >= 0}
    return dict(run=run, est=est, kf0=kf0, values1=values1, anchored=anchored, P1=P1, sel=sel, kept=kept)


@pytest.fixture(scope="module")
def kept_run():
    # without the 1e-9 ridge on the landmark blocks (see the batch-step test below)
    import vio.estimator.vision as vision_mod
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(vision_mod, "LANDMARK_RIDGE", 0.0)
        return kept_marginalised()


def test_kept_landmarks_are_the_most_observed_continuing_tracks(kept_run):
    est, kept, anchored = kept_run["est"], kept_run["kept"], kept_run["anchored"]
    assert len(kept) == N_KEPT and est.counters.landmarks_kept == N_KEPT
    assert set(kept.values()) <= anchored
    # keyframe 2 misses every 5th landmark: those have 3 observations, the others 4
    assert all(j % 5 != 0 for j in kept.values())
    assert est.kept == sorted(kept) and all(est.lmk.state[kept_run["run"]["chunk"][j]] == ACTIVE
                                            for j in kept.values())
    assert est.counters.chunks_consumed == len(anchored) - N_KEPT


def test_kept_landmark_prior_equals_gtsam_elimination(kept_run):
    """The prior after marginalising keyframe 0 with kept landmarks, against GTSAM: the
    factors on keyframe 0 and the global ones, the vision of the consumed chunks (every
    observation) and keyframe 0's own observations of the kept landmarks; keyframe 0 and
    the consumed landmarks eliminated. The kept points stay, as variables of the prior."""
    k, est, run = kept_run, kept_run["est"], kept_run["run"]
    kept_j = [k["kept"][key] for key in est.kept]
    consumed = k["anchored"] - set(kept_j)
    obs = [o for o in run["obs"] if o[1] in consumed or (o[1] in kept_j and o[0] == k["kf0"])]
    graph, vals = reference(est, obs, k["P1"].__getitem__, k["sel"], consumed | set(kept_j), k["values1"])
    pr = est.prior
    keep = state_keys([1, 2, 3])
    assert list(pr.keys) == keep + [L(key) for key in est.kept]
    assert list(pr.dims) == [6, 3, 6] * 3 + [1] + [3] * N_KEPT
    elim = ordering([X(k["kf0"]), V(k["kf0"]), B(k["kf0"])] + [L(j) for j in sorted(consumed)])
    _, rest = graph.linearize(vals).eliminatePartialSequential(elim)
    eh, eg, present = prior_errors(pr, rest, keep + [L(j) for j in kept_j])
    print(f"kept-landmark prior H err {eh:.2e}, g err {eg:.2e} over {len(present)} keys")
    assert eh < 1e-6 and eg < 1e-6
    assert all(rest.keys().count(L(j)) for j in kept_j)      # the kept points are in it


def test_step_after_marginalising_with_kept_landmarks_equals_the_batch_step(kept_run, monkeypatch):
    """Marginalisation is exact at its linearisation point, so the first Gauss-Newton step of
    the window after it (prior, kept points as dense variables, the other landmarks
    eliminated) is the step of the whole batch - every factor, keyframe 0 and every landmark
    in it - on the variables the window still has. A kept point whose later observations were
    dropped, or counted twice, or whose prior rows were misplaced, fails this.
    The window converged in its first step, so this one is second-order small: the 1e-9
    ridge on each eliminated landmark block (in the first solve and the marginalisation) alone
    is 1.5e-6 of it (measured, with and without kept points alike), so it is 0 for this
    window. What is left is rounding, amplified because the step is tiny: 2e-7, 5e-7 or
    1.2e-6 as the same sums are taken in another order (numpy einsum, per-keyframe products,
    GTSAM's C++ Hessian assembly; entrywise the systems agree to 4e-16), hence 3e-6."""
    import vio.estimator.vision as vision_mod
    monkeypatch.setattr(vision_mod, "LANDMARK_RIDGE", 0.0)
    k, est, run = kept_run, kept_run["est"], kept_run["run"]
    est.lam = 0.0                          # Gauss-Newton (optimise clamps it at the end of a frame)
    res, calls = optimise_spied(est)
    c = calls[0]
    assert c["lam"] == 0.0 and c["free"].all() and res.status == "estimating"
    graph, vals = reference(est, run["obs"], k["P1"].__getitem__, run["factors0"], set(range(N_LMK)), k["values1"])
    keys = state_keys([0, 1, 2, 3]) + [L(j) for j in range(N_LMK)]
    Lam, eta = dense(graph.linearize(vals), keys, [6, 3, 6] * 4 + [1] + [3] * N_LMK)
    sol = np.linalg.solve(Lam, eta)
    pos = {key: i for i, key in enumerate(keys)}
    starts = np.cumsum([0] + [6, 3, 6] * 4 + [1] + [3] * N_LMK)
    want = state_keys([1, 2, 3]) + [L(k["kept"][key]) for key in est.kept]
    ref = np.concatenate([sol[starts[pos[key]]:starts[pos[key] + 1]] for key in want])
    n = 15 * 3 + 1 + 3 * N_KEPT
    assert c["dx"].shape == (n,)
    sub = np.concatenate([np.arange(starts[pos[key]], starts[pos[key] + 1]) for key in want])
    ex = vec_err(c["dx"], ref, Lam[np.ix_(sub, sub)], power=0.5)
    print(f"step after marginalisation with kept points: err {ex:.2e} (D^1/2 units)")
    assert ex < 3e-6


def test_only_points_the_window_pins_are_kept():
    """window.kept_max_sigma_rel: a point whose weakest direction (from its window
    observations) is not pinned to that fraction of its distance is consumed, not kept. Here
    the points' depths are known to ~1-3 % (4 keyframes over 0.3 s, 3-6 m, 1 px): at 0.1 %
    none qualifies, at 5 % all of the N_KEPT most observed do."""
    for rel, n_kept in ((1e-3, 0), (0.05, N_KEPT)):
        est = solved(N_KEPT, rel)["est"]
        est.marginalise_oldest()
        assert est.counters.landmarks_kept == n_kept and len(est.kept) == n_kept
        assert est.counters.chunks_consumed == N_LMK - N_LATE - n_kept


# ---------------------------------------------------------------- first-estimate Jacobians
def moved_after_marginalising(fej):
    """The window optimised once and marginalised once, then its states moved off the
    prior's linearisation point (as later solves move them: 30 mrad, 3 cm, 3 cm/s, points
    1 cm), and optimise() run at that point with its reduced system captured."""
    run = solved(fej=fej)
    est = run["est"]
    est.marginalise_oldest()
    rng = np.random.default_rng(3)
    for kf in est.window:
        P = est.values.atPose3(X(kf.id))
        est.values.update(X(kf.id), P.retract(np.r_[rng.normal(0, 0.03, 3), rng.normal(0, 0.03, 3)]))
        est.values.update(V(kf.id), est.values.atVector(V(kf.id)) + rng.normal(0, 0.03, 3))
    late = [j for j, c in run["chunk"].items() if est.lmk.state[c] == ACTIVE]
    for j in late:
        est.lmk.P[run["chunk"][j]] += rng.normal(0, 0.01, 3)
    values = gtsam.Values(est.values)
    P = {j: est.lmk.P[run["chunk"][j]].copy() for j in late}
    factors = [f for f, _, _ in est.factors.items]
    est.lam = 0.0
    res, calls = optimise_spied(est)
    return dict(run=run, est=est, values=values, P=P, late=late, factors=factors, call=calls[0])


@pytest.fixture(scope="module")
def fej_pair():
    return {fej: moved_after_marginalising(fej) for fej in (False, True)}


def nullspace(est, values, kf_ids):
    """The unobservable directions of the window in its reduced layout ([pose 6, vel 3,
    bias 6] per keyframe, theta), at `values`: a global translation (3) and a rotation about
    gravity through the origin (yaw). GTSAM's pose tangent is [rot, trans] in the body frame."""
    e = -GRAV / np.linalg.norm(GRAV)
    N = np.zeros((15 * len(kf_ids) + 1, 4))
    for w, i in enumerate(kf_ids):
        Pw = values.atPose3(X(i))
        R, p, v = Pw.rotation().matrix(), Pw.translation(), np.asarray(values.atVector(V(i)))
        N[15 * w + 3:15 * w + 6, :3] = R.T                     # translation
        N[15 * w:15 * w + 3, 3] = R.T @ e                      # yaw
        N[15 * w + 3:15 * w + 6, 3] = R.T @ np.cross(e, p)
        N[15 * w + 6:15 * w + 9, 3] = np.cross(e, v)
    return N


def jacobian_point(est, values):
    """The values at which FEJ takes Jacobians: the prior's variables at its linearisation point."""
    jv = gtsam.Values(values)
    for key in est.prior.keys:
        jv.update(key, est.prior.lin.atPose3(key) if gtsam.Symbol(key).chr() == ord("x")
                  else est.prior.lin.atConstantBias(key) if gtsam.Symbol(key).chr() == ord("b")
                  else est.prior.lin.atVector(key))
    return jv


def test_fej_reduced_system_equals_gtsam_jacobians_at_the_first_estimate(fej_pair):
    """window.fej: the reduced normal equations of the moved window are those of GTSAM's graph
    (the estimator's factors, CustomFactor reprojections) with every Jacobian taken where the
    prior has its variables and every residual at the current estimate (A at the first
    estimate, b at the current), the landmarks (not in the prior) at their current points,
    plus the prior, landmarks eliminated. Without FEJ the same comparison fails: the
    Jacobians are at the current estimate."""
    for fej in (True, False):
        m = fej_pair[fej]
        est, run = m["est"], m["run"]
        ids = [1, 2, 3]
        keys = state_keys(ids) + [L(j) for j in m["late"]]
        order = ordering(keys)
        graph, vals = reference(est, run["obs"], m["P"].__getitem__, m["factors"], set(m["late"]), m["values"])
        jv = jacobian_point(est, m["values"])
        jvals = gtsam.Values(jv)
        for j in m["late"]:
            jvals.insert(L(j), m["P"][j])
        A, _ = graph.linearize(jvals).jacobian(order)
        _, b = graph.linearize(vals).jacobian(order)
        Lam, eta = A.T @ A, A.T @ b
        n = 15 * len(ids) + 1
        Hi = np.linalg.inv(Lam[n:, n:])
        Hr = Lam[:n, :n] - Lam[:n, n:] @ Hi @ Lam[n:, :n]
        gr = eta[:n] - Lam[:n, n:] @ Hi @ eta[n:]
        pr = est.prior
        dx = pr.dx(m["values"])
        Hr = Hr + pr.H
        gr = gr + pr.g - pr.H @ dx
        H, g = m["call"]["H"], m["call"]["g"]
        eh, eg = mat_err(H, Hr), vec_err(g, gr, Hr)
        print(f"fej={fej}: reduced H err {eh:.2e}, g err {eg:.2e}")
        if fej:
            assert eh < 1e-6 and eg < 1e-6
        else:
            assert eh > 1e-3


def test_fej_keeps_the_unobservable_directions_of_the_prior(fej_pair):
    """The point of FEJ: the new factors carry no information along the directions the
    prior's own linearisation leaves unobservable (global translation, yaw). With FEJ the
    window's information minus the prior's along those directions (at the prior's
    linearisation point) vanishes; without it the relinearised factors claim some - yaw
    information that no measurement gave."""
    spur = {}
    for fej in (True, False):
        m = fej_pair[fej]
        est = m["est"]
        Hn = m["call"]["H"] - est.prior.system(m["values"], est._layout()[0], m["call"]["N"], 1)[0]
        N = nullspace(est, jacobian_point(est, m["values"]), [1, 2, 3])
        Nn = N / np.linalg.norm(N, axis=0)
        # relative to what the factors know about the same states along any direction
        spur[fej] = float(np.abs(Nn.T @ Hn @ Nn).max() / np.abs(np.linalg.eigvalsh(Hn)).max())
        print(f"fej={fej}: information along the unobservable directions {spur[fej]:.2e} of the largest")
    assert spur[True] < 1e-9
    assert spur[False] > 1e3 * spur[True]
