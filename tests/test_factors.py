"""Analytic Jacobians of the td reprojection residual against numerical derivatives taken
through GTSAM's own Pose3 retraction (so they mix correctly with GTSAM's IMU factors)."""
import gtsam
import numpy as np
import pytest

from vio.factors.reprojection import reprojection


def _setup(seed=0, n=7, n_theta=3):
    rng = np.random.default_rng(seed)
    poses = [gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.3, 3)), rng.normal(0, 1, 3)) for _ in range(n)]
    T_bc = gtsam.Pose3(gtsam.Rot3.Expmap(np.array([-1.2, 0.05, -1.5])), np.array([0.05, -0.02, 0.01]))
    # points in front of each camera
    P = []
    for T in poses:
        Tc = T.compose(T_bc)
        P.append(Tc.transformFrom(np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(3, 8)])))
    P = np.array(P)
    z = rng.normal(0, 0.2, (n, 2))
    v = rng.normal(0, 1.0, (n, 2))
    coeff = np.column_stack([np.ones(n), rng.uniform(0.001, 0.02, n), rng.uniform(0, 10, n)])[:, :n_theta]
    s_lin = rng.normal(0, 0.01, n)
    theta = rng.normal(0, 0.01, n_theta)
    return poses, T_bc, P, z, v, coeff, s_lin, theta


def _eval(poses, T_bc, P, z, v, coeff, s_lin, theta, **kw):
    R = np.array([T.rotation().matrix() for T in poses])
    p = np.array([T.translation() for T in poses])
    return reprojection(R, p, T_bc.rotation().matrix(), T_bc.translation(), P, z, v, coeff,
                        s_lin, theta, want_ext=True, **kw)


def test_reprojection_jacobians_match_numerical():
    poses, T_bc, P, z, v, coeff, s_lin, theta = _setup()
    lin = _eval(poses, T_bc, P, z, v, coeff, s_lin, theta)
    eps = 1e-6
    n = len(poses)
    for i in range(n):
        for k in range(6):
            d = np.zeros(6); d[k] = eps
            pp = list(poses); pp[i] = poses[i].retract(d)
            pm = list(poses); pm[i] = poses[i].retract(-d)
            num = (_eval(pp, T_bc, P, z, v, coeff, s_lin, theta).r[i] - _eval(pm, T_bc, P, z, v, coeff, s_lin, theta).r[i]) / (2 * eps)
            np.testing.assert_allclose(lin.J_pose[i, :, k], num, atol=1e-6, rtol=1e-5)
        for k in range(3):
            Pp = P.copy(); Pp[i, k] += eps
            Pm = P.copy(); Pm[i, k] -= eps
            num = (_eval(poses, T_bc, Pp, z, v, coeff, s_lin, theta).r[i] - _eval(poses, T_bc, Pm, z, v, coeff, s_lin, theta).r[i]) / (2 * eps)
            np.testing.assert_allclose(lin.J_point[i, :, k], num, atol=1e-6, rtol=1e-5)
    for k in range(len(theta)):
        tp = theta.copy(); tp[k] += eps
        tm = theta.copy(); tm[k] -= eps
        num = (_eval(poses, T_bc, P, z, v, coeff, s_lin, tp).r - _eval(poses, T_bc, P, z, v, coeff, s_lin, tm).r) / (2 * eps)
        np.testing.assert_allclose(lin.J_theta[:, :, k], num, atol=1e-8)
    for k in range(6):
        d = np.zeros(6); d[k] = eps
        num = (_eval(poses, T_bc.retract(d), P, z, v, coeff, s_lin, theta).r - _eval(poses, T_bc.retract(-d), P, z, v, coeff, s_lin, theta).r) / (2 * eps)
        np.testing.assert_allclose(lin.J_ext[:, :, k], num, atol=1e-6, rtol=1e-5)


def _moving_camera(seed=4, n=6):
    """A body moving at u (m/s, world) and turning at w (rad/s, body frame), the camera on it
    at T_bc, static world points in front of the camera at t = 0; proj(t) is the physical
    projection (normalised coordinates) of every point by the camera at instant t."""
    T_bc = gtsam.Pose3(gtsam.Rot3.Expmap(np.array([-1.2, 0.05, -1.5])), np.array([0.05, -0.02, 0.01]))
    R0 = gtsam.Rot3.Expmap(np.array([0.2, -0.1, 0.4]))
    p0 = np.array([0.3, -0.2, 1.0])
    w = np.array([0.8, -1.5, 0.6])          # rad/s, body frame
    u = np.array([1.4, -0.5, 0.7])          # m/s, world frame

    def body(t):
        return gtsam.Pose3(R0.compose(gtsam.Rot3.Expmap(w * t)), p0 + u * t)

    rng = np.random.default_rng(seed)
    cam0 = body(0.0).compose(T_bc)
    P = np.array([cam0.transformFrom(np.array([rng.uniform(-1, 1), rng.uniform(-1, 1),
                                               rng.uniform(3, 6)])) for _ in range(n)])

    def proj(t):
        c = np.array([body(t).compose(T_bc).transformTo(x) for x in P])
        return c[:, :2] / c[:, 2:]
    return T_bc, body, u, w, P, proj


def test_td_jacobian_is_the_physical_rate_of_the_observation():
    """d r / d theta from the code (with the image velocity the estimator predicts from the
    state's velocity and body rate) against finite differences of the PHYSICAL prediction:
    the image was captured at t_cam + c.theta (t_imu = t_cam + td), so the predicted
    observation is the projection by the camera posed at that instant; moving theta by +-h
    means simulating the camera at two instants and projecting. Columns: td (c = 1) and
    the exposure slope (c = exposure_s)."""
    from vio.estimator.vision import predicted_image_velocity
    T_bc, body, u, w, P, proj = _moving_camera()
    n = len(P)
    s_lin = 0.004                           # the state instant (t_cam = 0)
    X = body(s_lin)
    Rs = np.array([X.rotation().matrix()] * n)
    ps = np.array([X.translation()] * n)
    v = predicted_image_velocity(np.arange(n), P, Rs, ps, np.tile(u, (n, 1)), np.tile(w, (n, 1)), T_bc)
    expo = np.linspace(0.002, 0.02, n)      # s
    coeff = np.column_stack([np.ones(n), expo])
    theta = np.array([s_lin, 0.0])          # linearised where the state sits: c.theta = s_lin
    z = proj(0.013)                         # any observation: it does not enter d r / d theta
    lin = _eval([X] * n, T_bc, P, z, v, coeff, np.full(n, s_lin), theta)
    h = 1e-6

    def capture(th):                        # physical prediction at t_cam + c.theta, per point
        t = coeff @ th
        return np.array([proj(ti)[i] for i, ti in enumerate(t)])
    for k in range(2):
        d = np.zeros(2); d[k] = h
        num = (capture(theta + d) - capture(theta - d)) / (2 * h)
        np.testing.assert_allclose(lin.J_theta[:, :, k], num, rtol=1e-5, atol=1e-8)
    # and the residual's own value there is the physical one: prediction minus observation
    np.testing.assert_allclose(lin.r, capture(theta) - z, atol=1e-12)


def test_td_shift_undoes_a_physically_late_capture():
    """The sign and size of the td shift from physics, not from the residual's formula: a
    body moving and turning (_moving_camera), a static point, the camera capturing at the
    true instant t_cam + td in the IMU clock (t_imu = t_cam + td) while the state sits at
    t_cam + s_lin. The observation z is the projection at the capture instant, the image
    velocity the numerical derivative of the projection at the state instant. With theta =
    the true td the residual vanishes to second order in td - s_lin; with no shift it is
    the v (td - s_lin) of the motion; with the opposite sign it doubles."""
    T_bc, body, _, _, P, proj = _moving_camera()
    s_lin, td = 0.004, 0.013                # the state instant and the true capture instant
    z = proj(td)
    h = 1e-6
    v = (proj(s_lin + h) - proj(s_lin - h)) / (2 * h)
    n = len(P)
    poses = [body(s_lin)] * n
    coeff = np.ones((n, 1))

    def r(theta):
        return _eval(poses, T_bc, P, z, v, coeff, np.full(n, s_lin), np.array([theta])).r

    r_true, r_none, r_wrong = r(td), r(s_lin), r(2 * s_lin - td)
    np.testing.assert_allclose(np.abs(r_none), np.abs(v * (td - s_lin)), rtol=0.05)
    assert np.max(np.abs(r_true)) < 0.05 * np.max(np.abs(r_none)), (r_true, r_none)
    np.testing.assert_allclose(np.abs(r_wrong), 2 * np.abs(r_none), rtol=0.05)
