"""Satellite frames (vio.estimator.satellites): a dropped frame's pose as a function of the
keyframes around it, its Jacobian maps against numerical derivatives, the vision normal
equations mapped onto the slots against a dense reference, and on a run: the satellites'
observations carry td information the keyframes alone do not."""
import gtsam
import numpy as np
import pytest

from vio.datasets.sim import simulate
from vio.estimator.satellites import (FrameMap, Satellite, bias_derivatives, frame_map, frame_poses, layout,
                                      velocities)
from vio.estimator.vision import LANDMARK_RIDGE, VisionTerm
from vio.estimator.window import Keyframe
from vio.pipeline import run_sequence

TD = -0.012          # t_imu = t_cam + td: camera stamps 12 ms late


def _kf(i, t):
    return Keyframe(i, t, np.ones(1), 0.0, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)),
                    np.zeros(0), np.zeros(0, np.int64))


def _pose(rng):
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))


G = np.array([0.0, 0.0, -9.81])


def _pims(rng, t_b=0.13, t_c=0.30, dt=0.005):
    """Preintegrations a -> b and a -> c of one random motion (gyro ~1 rad/s, accel ~2 m/s^2)."""
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    params.setGyroscopeCovariance(np.eye(3) * 1e-6)
    params.setAccelerometerCovariance(np.eye(3) * 1e-4)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    bias = gtsam.imuBias.ConstantBias(rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.01)
    ab = gtsam.PreintegratedCombinedMeasurements(params, bias)
    ac = gtsam.PreintegratedCombinedMeasurements(params, bias)
    n_b, n_c = int(round(t_b / dt)), int(round(t_c / dt))
    for k in range(n_c):
        gy, acc = rng.normal(size=3), rng.normal(size=3) * 2 + np.array([0, 0, 9.81])
        ac.integrateMeasurement(acc, gy, dt)
        if k < n_b:
            ab.integrateMeasurement(acc, gy, dt)
    return ab, ac, bias


def _satellite(rng):
    a, b, c = _kf(0, 0.0), _kf(1, 0.13), _kf(2, 0.30)
    ab, ac, bias = _pims(rng)
    return a, b, c, ab, ac, bias, Satellite.make(b, a.id, c.id, ab, ac, G, bias)


def test_satellite_pose_is_the_imus_whatever_the_velocity():
    """Given a's pose and c's position, b's pose is the IMU's: the same as GTSAM's
    prediction from a's state for ANY velocity of a (the velocity is eliminated)."""
    rng = np.random.default_rng(0)
    a, b, c, ab, ac, bias, s = _satellite(rng)
    assert s.f == pytest.approx(0.13 / 0.30)
    Pa = _pose(rng)
    for va in (np.zeros(3), np.array([1.5, -0.3, 0.2]), rng.normal(size=3) * 5):
        nav = gtsam.NavState(Pa, va)
        pb, pc = ab.predict(nav, bias), ac.predict(nav, bias)
        Rb, p_b = s.pose(Pa.rotation().matrix(), Pa.translation(), pc.attitude().matrix(), np.asarray(pc.position()))
        np.testing.assert_allclose(Rb, pb.attitude().matrix(), atol=1e-12)
        np.testing.assert_allclose(p_b, np.asarray(pb.position()), atol=1e-10)
        np.testing.assert_allclose(velocities([s], Pa.rotation().matrix()[None], va[None])[0],
                                   np.asarray(pb.velocity()), atol=1e-10)
    # at another bias, after refresh, again GTSAM's (bias-corrected) prediction
    b2 = gtsam.imuBias.ConstantBias(bias.accelerometer() + 0.02, bias.gyroscope() - 0.003)
    s.refresh(b2)
    nav = gtsam.NavState(Pa, np.array([0.4, 0.1, 0.0]))
    pb, pc = ab.predict(nav, b2), ac.predict(nav, b2)
    Rb, p_b = s.pose(Pa.rotation().matrix(), Pa.translation(), pc.attitude().matrix(), np.asarray(pc.position()))
    np.testing.assert_allclose(p_b, np.asarray(pb.position()), atol=1e-10)
    np.testing.assert_allclose(Rb, pb.attitude().matrix(), atol=1e-12)


def _parents(rng, ac, bias, rot_err=1e-3):
    """a's pose at random, c's the IMU's prediction from it turned by rot_err rad (the
    window's estimate disagrees with the gyro by that much; ~1e-4 in a run)."""
    Pa = _pose(rng)
    pc = ac.predict(gtsam.NavState(Pa, rng.normal(size=3)), bias)
    Rc = pc.attitude().matrix() @ gtsam.Rot3.Expmap(rng.normal(size=3) * rot_err / np.sqrt(3)).matrix()
    return Pa, gtsam.Pose3(gtsam.Rot3(Rc), pc.position())


def test_satellite_bias_map_is_its_pose_derivative():
    """Mb: the satellite's pose change (its tangent) per unit change of a's bias, against
    the pose from terms refreshed at a changed bias (parents 1e-3 rad off the gyro: Mb is
    first order in that). The bridge cancels most of the gyro bias's turn: what is left is
    the ramp's bend while the body turns."""
    rng = np.random.default_rng(4)
    a, b, c, ab, ac, bias, s = _satellite(rng)
    Pa, Pc = _parents(rng, ac, bias)
    Ra, Rc = Pa.rotation().matrix(), Pc.rotation().matrix()
    Rb, pb = s.pose(Ra, Pa.translation(), Rc, Pc.translation())
    P0 = gtsam.Pose3(gtsam.Rot3(Rb), pb)
    Mb = s.Mb.copy()
    for k, eps in enumerate((1e-2,) * 3 + (1e-3,) * 3):
        bv = bias.vector().copy()
        bv[k] += eps
        s.refresh(gtsam.imuBias.ConstantBias(bv[:3], bv[3:]))
        R, p = s.pose(Ra, Pa.translation(), Rc, Pc.translation())
        d = P0.localCoordinates(gtsam.Pose3(gtsam.Rot3(R), p)) / eps
        # atol: Mb leaves out u (the bridge's turn, f x 1e-3 rad) against dR_ab's own bias
        # derivative (~t = 0.13 s): 4e-4 x 0.13 = 5e-5
        np.testing.assert_allclose(d, Mb[:, k], rtol=2e-3, atol=1e-4)
    assert np.abs(Mb[3:, :3]).max() > 1e-3          # accel bias moves the position
    assert np.abs(Mb[:3, :3]).max() == 0            # ... not the rotation


def test_bias_derivatives_are_gtsams_bias_correction():
    """bias_derivatives: GTSAM's bias-corrected prediction is linear in the bias change for
    the position and velocity (the tangent preintegration), so a bias 0.05 m/s^2 / 0.01 rad/s
    off predicts p, v to roundoff from the derivatives; the rotation's right perturbation
    matches a central difference at the preintegration's own bias."""
    rng = np.random.default_rng(7)
    ab, _, bias = _pims(rng)
    J = bias_derivatives(ab)
    assert bias_derivatives(ab) is J                    # once per preintegration
    b0 = bias.vector()
    nav = gtsam.NavState()
    s0 = ab.predict(nav, bias)
    d = np.r_[rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.01]
    s1 = ab.predict(nav, gtsam.imuBias.ConstantBias(b0[:3] + d[:3], b0[3:] + d[3:]))
    np.testing.assert_allclose(np.asarray(s1.position()) - np.asarray(s0.position()), J[3:6] @ d, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(s1.velocity()) - np.asarray(s0.velocity()), J[6:9] @ d, rtol=0, atol=1e-12)
    for k in range(6):
        e = np.eye(6)[k] * 1e-5
        rp, rm = (ab.predict(nav, gtsam.imuBias.ConstantBias(b[:3], b[3:])).attitude() for b in (b0 + e, b0 - e))
        num = gtsam.Rot3.Logmap(rm.between(rp)) / 2e-5
        np.testing.assert_allclose(J[:3, k], num, rtol=0, atol=2e-4 * max(1.0, np.abs(J[:3]).max()))
    assert np.abs(J[:3, 3:]).max() > 0.05               # the gyro bias turns the rotation ...
    assert np.abs(J[:3, :3]).max() == 0                 # ... the accel bias does not


def test_satellite_rotation_is_bridged_between_its_parents():
    """A gyro bias error is a rotation ramp from a. With a and c at the truth, the satellite
    refreshed at a wrong gyro bias (0.02 rad/s) keeps its rotation to the bridge's remainder
    (measured 0.8 % of it: the ramp is not straight while the body turns at ~1 rad/s), not the
    ramp's t x 0.02 rad = 2.6e-3 rad that R_a dR_ab alone would carry."""
    rng = np.random.default_rng(5)
    a, b, c, ab, ac, bias, s = _satellite(rng)
    Pa = _pose(rng)
    nav = gtsam.NavState(Pa, np.array([0.5, -0.2, 0.1]))
    true_b, true_c = ab.predict(nav, bias), ac.predict(nav, bias)
    dg = np.array([0.02, -0.01, 0.012])
    s.refresh(gtsam.imuBias.ConstantBias(bias.accelerometer(), bias.gyroscope() + 0.02 * dg / np.linalg.norm(dg)))
    Ra, Rb_true = Pa.rotation().matrix(), true_b.attitude().matrix()
    Rb, _ = s.pose(Ra, Pa.translation(), true_c.attitude().matrix(), np.asarray(true_c.position()))
    err = np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(Rb_true.T @ Rb)))
    unbridged = np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(Rb_true.T @ Ra @ s.dR)))
    assert unbridged > 2e-3
    assert err < 0.03 * unbridged, (err, unbridged)        # measured 0.008


def test_satellite_maps_are_its_pose_derivatives():
    """Ma, Mc against numerical derivatives, with the parents far from the IMU (any
    rotations: the maps are exact) and near it (the bridge: c's rotation moves b's by the
    time fraction)."""
    rng = np.random.default_rng(1)
    a, b, c, ab, ac, bias, s = _satellite(rng)
    for Pa, Pc in ((_pose(rng), _pose(rng)), _parents(rng, ac, bias)):
        Rb, pb = s.pose(Pa.rotation().matrix(), Pa.translation(), Pc.rotation().matrix(), Pc.translation())
        Ma, Mc = s.maps(Pa.rotation().matrix(), Pc.rotation().matrix())
        P0 = gtsam.Pose3(gtsam.Rot3(Rb), pb)
        eps = 1e-6
        for M, which in ((Ma, "a"), (Mc, "c")):
            J = np.zeros((6, 6))
            for k in range(6):
                d = np.zeros(6)
                d[k] = eps
                A = Pa.retract(d) if which == "a" else Pa
                C = Pc.retract(d) if which == "c" else Pc
                R, p = s.pose(A.rotation().matrix(), A.translation(), C.rotation().matrix(), C.translation())
                J[:, k] = P0.localCoordinates(gtsam.Pose3(gtsam.Rot3(R), p)) / eps
            np.testing.assert_allclose(J, M, atol=2e-6)
        # the position follows both ends by the time fraction, the rotation not c's position
        assert np.abs(Mc[3:, :3]).max() == 0 and np.abs(Mc[:3, 3:]).max() == 0
    # near the IMU, c's rotation moves b's by f (in b's frame: dR_bc)
    np.testing.assert_allclose(Mc[:3, :3], s.f * s.dR.T @ s.dRc, atol=2e-3)


def test_frame_map_orders_frames_and_matches_each_satellite():
    rng = np.random.default_rng(2)
    window = [_kf(0, 0.0), _kf(4, 0.3), _kf(7, 0.6)]
    P = {k.id: _pose(rng) for k in window}
    sats = []
    for bid, t, ai, ci in ((5, 0.4, 4, 7), (1, 0.1, 0, 4), (2, 0.2, 0, 4)):
        ab, ac, bias = _pims(rng, t - 0.3 * (ai == 4), 0.3)
        sats.append(Satellite.make(_kf(bid, t), ai, ci, ab, ac, G, bias))
    Rs = np.array([P[k.id].rotation().matrix() for k in window])
    ps = np.array([P[k.id].translation() for k in window])
    lay = layout(window, sats)
    frames, fm = lay.frames, frame_map(lay, Rs)
    assert [f.id for f in frames] == [0, 1, 2, 4, 5, 7]
    assert fm.nW == 9                      # 3 pose blocks, 3 bias blocks, 3 satellite errors
    (sa, A), (sc, C), (sb, Bm), (sn, N) = fm.parts
    np.testing.assert_array_equal(sa, [0, 0, 0, 1, 1, 2])
    np.testing.assert_array_equal(sc, [-1, 1, 1, -1, 2, -1])
    np.testing.assert_array_equal(sb, [-1, 3, 3, -1, 4, -1])
    np.testing.assert_array_equal(sn, [-1, 7, 8, -1, 6, -1])      # 6 + the satellite's index
    np.testing.assert_array_equal(N[sn >= 0], np.repeat(np.eye(6)[None], 3, 0))
    x, sd, Lam = fm.nuisance_dims(2)
    np.testing.assert_array_equal(sd, np.arange(36, 54))
    np.testing.assert_array_equal(x, np.r_[0:36, 54:56])
    np.testing.assert_allclose(Lam[:6, :6], sats[0].noise_info())
    # exact satellites (window.satellites_imu_noise false): no error blocks
    assert frame_map(layout(window, sats, imu_noise=False), Rs).nW == 6
    R, p = frame_poses(lay, Rs, ps)
    by = {s.kf.id: s for s in sats}
    slot = {k.id: w for w, k in enumerate(window)}
    for i, f in enumerate(frames):
        if f.id in by:
            s = by[f.id]
            Rb, pb = s.pose(Rs[slot[s.a]], ps[slot[s.a]], Rs[slot[s.c]], ps[slot[s.c]])
            Ma, Mc = s.maps(Rs[slot[s.a]], Rs[slot[s.c]])
            np.testing.assert_allclose(A[i], Ma, atol=1e-12)
            np.testing.assert_allclose(C[i], Mc, atol=1e-12)
            np.testing.assert_array_equal(Bm[i], s.Mb)
        else:
            Rb, pb = Rs[slot[f.id]], ps[slot[f.id]]
            np.testing.assert_array_equal(A[i], np.eye(6))
        np.testing.assert_allclose(R[i], Rb, atol=1e-12)
        np.testing.assert_allclose(p[i], pb, atol=1e-12)
    # the newest slots' frames: a satellite is newest when its first keyframe is
    np.testing.assert_array_equal(fm.frame_mask(np.array([False, True, True])), [0, 0, 0, 1, 1, 1])


def _random_system(rng, fm, nW, nL, ng, p_seen):
    """Random whitened rows of observations (each frame of fm sees each of nL landmarks with
    probability p_seen), their mapped vision blocks, and the dense reference: J over
    [fm's blocks | ng global dims | points] (each frame's pose Jacobian times M on each of
    its parts) and the residuals r."""
    obs = [(f, l) for f in range(fm.nF) for l in range(nL) if rng.random() < p_seen]
    w = np.array([o[0] for o in obs])
    lm = np.array([o[1] for o in obs])
    F = rng.normal(size=(w.size, 2, 10 + ng))
    vis = VisionTerm.normal_equations(F, w, lm, nL, nW, ng, fm)
    D = 6 * fm.nW + ng
    J = np.zeros((2 * w.size, D + 3 * nL))
    r = np.zeros(2 * w.size)
    for i, (f, l) in enumerate(obs):
        rows = slice(2 * i, 2 * i + 2)
        for blk, M in fm.parts:
            if blk[f] >= 0:
                J[rows, 6 * blk[f]:6 * blk[f] + 6] += F[i, :, :6] @ M[f]
        J[rows, 6 * fm.nW:D] = F[i, :, 6:6 + ng]
        J[rows, D + 3 * l:D + 3 * l + 3] = F[i, :, 6 + ng:9 + ng]
        r[rows] = F[i, :, 9 + ng]
    return w, lm, F, vis, J, r, D


def test_mapped_normal_equations_equal_the_dense_chain_rule():
    """Random whitened rows over frames; the mapped blocks must be the normal equations of
    the stacked Jacobian [J A on slot a + J C on slot c | J_glob | J_point | r]."""
    rng = np.random.default_rng(3)
    nW, ng, nL = 4, 2, 7
    # frames: slot 0, two satellites (0,1), slot 1, one satellite (1,2), slot 2, slot 3;
    # blocks: 4 poses, then 4 biases (a satellite's third part: its a's bias)
    sa = np.array([0, 0, 0, 1, 1, 2, 3])
    sc = np.array([-1, 1, 1, -1, 2, -1, -1])
    sb = np.where(sc >= 0, nW + sa, -1)
    A = np.array([np.eye(6) if c < 0 else rng.normal(size=(6, 6)) for c in sc])
    C = np.array([np.zeros((6, 6)) if c < 0 else rng.normal(size=(6, 6)) for c in sc])
    Bm = np.array([np.zeros((6, 6)) if c < 0 else rng.normal(size=(6, 6)) for c in sc])
    fm = FrameMap(2 * nW, [(sa, A), (sc, C), (sb, Bm)])
    w, lm, F, vis, J, r, D = _random_system(rng, fm, nW, nL, ng, 0.7)
    H, g = J.T @ J, -J.T @ r
    np.testing.assert_allclose(vis["Hxx"], H[:D, :D], atol=1e-10)
    np.testing.assert_allclose(vis["gx"], g[:D], atol=1e-10)
    np.testing.assert_allclose(vis["Bt"], H[:D, D:].reshape(D, nL, 3).transpose(0, 2, 1), atol=1e-10)
    Hll = np.array([H[D + 3 * l:D + 3 * l + 3, D + 3 * l:D + 3 * l + 3] for l in range(nL)])
    np.testing.assert_allclose(vis["Hll"], Hll, atol=1e-10)
    # keyframes only: the mapped path is the plain one
    k = sc[w] < 0
    remap = np.cumsum(sc < 0) - 1
    plain = VisionTerm.normal_equations(F[k], remap[w[k]], lm[k], nL, nW, ng)
    fk = FrameMap(nW, [(np.arange(nW), np.repeat(np.eye(6)[None], nW, 0))])
    mapped = VisionTerm.normal_equations(F[k], remap[w[k]], lm[k], nL, nW, ng, fk)
    for key in ("Hxx", "gx", "Bt", "Hll", "gl"):
        np.testing.assert_allclose(mapped[key], plain[key], atol=1e-10)
    # the clock-step test's shortcut (the extra td column from the stored Schur complement)
    # equals the direct elimination with satellites too
    vis["rows"] = (F, w, lm, nL)
    vis["proj"] = fm
    Hv, gv, Hinv, C_ = VisionTerm.eliminate_landmarks(vis, want_c=True)
    vis["schur"] = (Hv, gv, C_, Hinv)
    newest = np.array([False, False, True, True])
    keep = np.ones(w.size, bool)
    Hs, gs = VisionTerm.split_column_eliminated(vis, keep, newest, 1)
    Hd, gd = VisionTerm.eliminate_landmarks(VisionTerm.with_split_column(vis, keep, newest, 1))[:2]
    np.testing.assert_allclose(Hs, Hd, atol=1e-8 * np.abs(Hd).max())
    np.testing.assert_allclose(gs, gd, atol=1e-8 * np.abs(gd).max())


def test_satellite_errors_are_eliminated_as_in_the_dense_system():
    """With the satellites' pose errors (a fourth part onto their own blocks, zero-mean prior
    of information Lam): the reduced system after the landmarks AND those errors are
    eliminated, the landmark steps of its solution, and the clock-step test's shortcut, all
    equal the dense system's (J over [slots | errors | glob | points], Lam added)."""
    rng = np.random.default_rng(5)
    nW, ng, nL = 3, 2, 9
    sa = np.array([0, 0, 1, 1, 1, 2])
    sc = np.array([-1, 1, -1, 2, 2, -1])
    si = np.cumsum(sc >= 0) - 1
    S = int((sc >= 0).sum())
    sb = np.where(sc >= 0, nW + sa, -1)
    sn = np.where(sc >= 0, 2 * nW + si, -1)
    A = np.array([np.eye(6) if c < 0 else rng.normal(size=(6, 6)) for c in sc])
    C = np.array([np.zeros((6, 6)) if c < 0 else rng.normal(size=(6, 6)) for c in sc])
    Bm = np.array([np.zeros((6, 6)) if c < 0 else rng.normal(size=(6, 6)) for c in sc])
    N = np.array([np.zeros((6, 6)) if c < 0 else np.eye(6) for c in sc])
    Q = rng.normal(size=(S, 6, 6))
    info = np.matmul(Q, Q.transpose(0, 2, 1)) + 0.5 * np.eye(6)
    fm = FrameMap(2 * nW + S, [(sa, A), (sc, C), (sb, Bm), (sn, N)], (2 * nW, info))
    w, lm, F, vis, J, r, D = _random_system(rng, fm, nW, nL, ng, 0.8)
    nB = fm.nW
    H, g = J.T @ J, -J.T @ r
    sd = np.arange(6 * 2 * nW, 6 * nB)
    x = np.r_[0:6 * 2 * nW, 6 * nB:D]
    for j in range(S):
        H[sd[6 * j:6 * j + 6, None], sd[None, 6 * j:6 * j + 6]] += info[j]
    pts = np.arange(D, D + 3 * nL)
    H[pts, pts] += LANDMARK_RIDGE
    # the reference: eliminate points and errors densely
    e = np.r_[sd, pts]
    K = np.linalg.solve(H[np.ix_(e, e)], np.column_stack([H[np.ix_(e, x)], g[e]]))
    Hr = H[np.ix_(x, x)] - H[np.ix_(x, e)] @ K[:, :-1]
    gr = g[x] - H[np.ix_(x, e)] @ K[:, -1]
    Hv, gv, Hinv, C_ = VisionTerm.eliminate_landmarks(vis, want_c=True)
    np.testing.assert_allclose(Hv, Hr, atol=1e-9 * np.abs(Hr).max())
    np.testing.assert_allclose(gv, gr, atol=1e-9 * np.abs(gr).max())
    # the step: the reduced system plus a prior on the slots (the rest of the window), back
    # substituted, equals the full system's solution
    Hp = 3.0 * np.eye(x.size)
    dx = np.linalg.solve(Hv + Hp, gv)
    Hf = H.copy()
    Hf[np.ix_(x, x)] += Hp
    full = np.linalg.solve(Hf, g)
    np.testing.assert_allclose(dx, full[x], atol=1e-9 * np.abs(full).max())
    dP = VisionTerm.back_substitute(vis, dx)
    np.testing.assert_allclose(dP.ravel(), full[pts], atol=1e-8 * np.abs(full).max())
    # the clock-step test's shortcut equals its direct elimination with the errors too
    vis["rows"] = (F, w, lm, nL)
    vis["proj"] = fm
    vis["schur"] = (*vis["full"], C_, Hinv)
    newest = np.array([False, True, True])
    for keep in (np.ones(w.size, bool), rng.random(w.size) < 0.85):
        Hs, gs = VisionTerm.split_column_eliminated(vis, keep, newest, 1)
        Hd, gd = VisionTerm.eliminate_landmarks(VisionTerm.with_split_column(vis, keep, newest, 1))[:2]
        assert Hs.shape == (x.size + 1,) * 2
        np.testing.assert_allclose(Hs, Hd, atol=1e-8 * np.abs(Hd).max())
        np.testing.assert_allclose(gs, gd, atol=1e-8 * np.abs(gd).max())


def test_satellite_noise_is_the_imus():
    """A satellite's pose error from the IMU's white noise (noise_cov) against Monte Carlo:
    2000 noisy copies of one 1 s motion (gyro ~1 rad/s, anisotropic noise 30x a MEMS's),
    the satellite at 0.45 s; every covariance entry within 0.15 of its sigmas' product (the
    sampling error is ~0.03; measured 0.07). Without the cross-covariance of the two
    preintegrations the worst entry is 0.79 off, with GTSAM's rotation coordinates taken as
    the right perturbation 0.38."""
    rng = np.random.default_rng(0)
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    qg, qa = 5e-3, 6e-2
    Gd, Ad = np.array([1.0, 0.2, 0.5]), np.array([0.3, 1.0, 0.6])
    params.setGyroscopeCovariance(qg ** 2 * np.diag(Gd))
    params.setAccelerometerCovariance(qa ** 2 * np.diag(Ad))
    params.setBiasOmegaCovariance(1e-14 * np.eye(3))
    params.setBiasAccCovariance(1e-14 * np.eye(3))
    params.setIntegrationCovariance(1e-16 * np.eye(3))
    dt, nb, nc = 0.005, 90, 200
    t = np.arange(nc) * dt
    gyro = np.c_[0.8 * np.sin(2 * t), 0.5 + 0 * t, 1.2 * np.cos(1.5 * t)]
    acc = np.c_[np.cos(t), 9.81 + 0.3 * np.sin(3 * t), 0.5 + 0 * t]
    bias = gtsam.imuBias.ConstantBias()

    def sat(gy, ac):
        ab = gtsam.PreintegratedCombinedMeasurements(params, bias)
        ac_ = gtsam.PreintegratedCombinedMeasurements(params, bias)
        for k in range(nc):
            ac_.integrateMeasurement(ac[k], gy[k], dt)
            if k < nb:
                ab.integrateMeasurement(ac[k], gy[k], dt)
        return Satellite.make(_kf(1, nb * dt), 0, 2, ab, ac_, G, bias)

    Ra = gtsam.Rot3.Expmap(np.array([0.3, -0.2, 1.0])).matrix()
    pa, pc = np.array([1.0, 2.0, 3.0]), np.array([2.0, 1.0, 3.5])
    s0 = sat(gyro, acc)
    Rc = Ra @ s0.dRc                    # the window's c agrees with the noise-free gyro
    Rb0, pb0 = s0.pose(Ra, pa, Rc, pc)
    E = []
    for _ in range(2000):
        s = sat(gyro + rng.normal(size=gyro.shape) * qg * np.sqrt(Gd / dt),
                acc + rng.normal(size=acc.shape) * qa * np.sqrt(Ad / dt))
        Rb, pb = s.pose(Ra, pa, Rc, pc)
        E.append(np.r_[gtsam.Rot3.Logmap(gtsam.Rot3(Rb0.T @ Rb)), Rb0.T @ (pb - pb0)])
    Cmc = np.cov(np.array(E).T)
    Cm = np.linalg.inv(s0.noise_info())
    sd = np.sqrt(np.diag(Cm))
    assert np.abs((Cmc - Cm) / np.outer(sd, sd)).max() < 0.15


@pytest.fixture(scope="module")
def slalom(tmp_path_factory):
    d = tmp_path_factory.mktemp("sat") / "seq"
    simulate(route="slalom", speed=1.0, duration=12.0, seed=1, still_start_s=0.0,
             effects=[f"time_offset:td_ms={TD * 1e3:g}"]).write(d)
    return d


def test_satellites_keep_the_dropped_frames_td_information(slalom):
    """A 1.0 m/s slalom started in motion drops most frames as no keyframe; once the start
    window has closed (8 s here: satellites are made only after it) their observations kept
    as satellites pin td better (measured on these 12 s: sigma 1.97 ms without, 1.37 ms with
    43 satellites), and its error is still a draw of its sigma (+1.08 / +0.12 ms). With the
    satellites' IMU noise modelled (window.satellites_imu_noise) they keep a little less
    (measured: sigma 1.373 -> 1.377 ms; the IMU pins their poses ~8x better than the tracks).
    With keyframes 3x further apart while satellites are made (window.satellites_kf_factor,
    the default) more frames are dropped, and td is still within 3 sigma."""
    out = {}
    for on in (False, "x1", "noise", True):
        w = {"satellites": bool(on), "satellites_imu_noise": on == "noise"}
        if on in ("x1", "noise"):
            w["satellites_kf_factor"] = 1.0
        out[on] = run_sequence(slalom, slalom.parent / f"run_{on}", config={"window": w}, td_mode="online",
                               td_init_ms=0.0, progress=False)
    off, on, noisy, x3 = out[False], out["x1"], out["noise"], out[True]
    assert noisy["counters"]["satellites"] == on["counters"]["satellites"]
    assert 0.999 * on["td_sigma_s"] < noisy["td_sigma_s"] < 1.05 * on["td_sigma_s"], (noisy["td_sigma_s"], on["td_sigma_s"])
    assert off["counters"]["satellites"] == 0
    assert 20 < on["counters"]["satellites"] < on["counters"]["frames_dropped_not_keyframe"]
    assert on["td_sigma_s"] < 0.8 * off["td_sigma_s"], (on["td_sigma_s"], off["td_sigma_s"])
    # 4 s of satellites at 20 Hz: ~13 keyframes at x1, ~5 at x3 (measured 6 more dropped)
    assert x3["counters"]["frames_dropped_not_keyframe"] >= on["counters"]["frames_dropped_not_keyframe"] + 4
    assert x3["counters"]["satellites"] >= on["counters"]["satellites"] + 4
    for s in (off, on, noisy, x3):
        assert abs(s["td_final_s"] - TD) < 3 * s["td_sigma_s"], (s["td_final_s"], s["td_sigma_s"])
