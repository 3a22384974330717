"""Analytic Jacobians of the td reprojection residual against numerical derivatives taken
through GTSAM's own Pose3 retraction (so they mix correctly with GTSAM's IMU factors)."""
import gtsam
import numpy as np
import pytest

from vio_factors.reprojection import reprojection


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


def test_td_jacobian_is_image_velocity_with_our_sign():
    """t_imu = t_cam + td: a feature moving at v seen at a later true instant than the
    state instant (td > s_lin) must be corrected back along -v, so dr/dtd = +v."""
    poses, T_bc, P, z, v, coeff, s_lin, theta = _setup(n_theta=1)
    lin = _eval(poses, T_bc, P, z, v, coeff, s_lin, theta)
    np.testing.assert_allclose(lin.J_theta[:, :, 0], v)


def test_time_shift_equals_observation_moved_along_velocity():
    """Physical check of the sign: an observation taken at true time t + d of a feature at
    z0 + v*t has z = z0 + v*d; with td - s_lin = d the residual must vanish."""
    poses, T_bc, P, z, v, coeff, s_lin, theta = _setup(n_theta=1)
    lin0 = _eval(poses, T_bc, P, z, v, coeff, np.zeros(len(poses)), np.zeros(1))
    z_at_state = z + lin0.r            # exact projection at the state instant
    d = 0.013
    z_late = z_at_state + v * d        # what a camera captured d s after the state sees
    lin = _eval(poses, T_bc, P, z_late, v, coeff, np.zeros(len(poses)), np.array([d]))
    np.testing.assert_allclose(lin.r, 0, atol=1e-12)
