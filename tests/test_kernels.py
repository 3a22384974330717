"""The compiled vision loops (vio.estimator.kernels) against the numpy definitions they
replace: the whitened rows against vio.factors.reprojection (itself checked against
numerical derivatives in test_factors) and VisionTerm.rows_from, with and without the
extrinsic, td free and fixed, inliers and Huber-weighted outliers. (The mapped normal
equations are held to the dense chain rule in test_satellites.)"""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from vio.configs.loader import load_config
from vio.estimator.vision import BEHIND_CAMERA_COST, VisionTerm
from vio.factors.reprojection import reprojection

CFG = load_config()


def _problem(rng, n=300, nF=7, nL=60, nt=2):
    Rs = np.array([gtsam.Rot3.Expmap(rng.normal(scale=0.3, size=3)).matrix() for _ in range(nF)])
    ps = rng.normal(scale=0.5, size=(nF, 3))
    Tbc = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(scale=0.1, size=3)), rng.normal(scale=0.05, size=3))
    w = np.sort(rng.integers(0, nF, n))
    lm = rng.integers(0, nL, n)
    # points ~4 m ahead of each observing camera (positive depth)
    Rc = Rs @ Tbc.rotation().matrix()
    pc = ps + np.einsum("fij,j->fi", Rs, Tbc.translation())
    P = np.empty((nL, 3))
    for l in range(nL):
        i = np.nonzero(lm == l)[0]
        f = w[i[0]] if i.size else 0
        P[l] = pc[f] + Rc[f] @ np.r_[rng.normal(scale=1.0, size=2), 4.0]
    ob = dict(w=w, lm=lm, z=np.zeros((n, 2)), v=rng.normal(scale=0.5, size=(n, 2)),
              coeff=rng.normal(size=(n, nt)), s_lin=rng.normal(scale=0.01, size=n))
    theta = rng.normal(scale=0.01, size=nt)
    # measurements at the projections plus 1 px noise (focal 450), 40 % of them 6 px off
    # (Huber-weighted)
    r0 = reprojection(Rs[w], ps[w], Tbc.rotation().matrix(), Tbc.translation(), P[lm], ob["z"], ob["v"],
                      ob["coeff"], ob["s_lin"], theta, want_jacobians=False).r
    gross = rng.random(n) < 0.4
    ob["z"] = r0 + rng.normal(scale=1.0 / 450, size=(n, 2)) + gross[:, None] * 6.0 / 450
    return ob, Rs, ps, Tbc, theta, P


@pytest.mark.parametrize("ext", [False, True])
@pytest.mark.parametrize("theta_free", [True, False])
def test_whitened_rows_equal_the_numpy_definition(ext, theta_free):
    rng = np.random.default_rng(5)
    ob, Rs, ps, Tbc, theta, P = _problem(rng)
    vt = VisionTerm(CFG["vision"], 450.0, ["exposure"], ext)
    ng = theta.size + (6 if ext else 0)
    r, depth, e, F = vt._kernel_rows(ob, slice(None), Rs, ps, Tbc, theta, P, True, theta_free)
    w, lm = ob["w"], ob["lm"]
    lin = reprojection(Rs[w], ps[w], Tbc.rotation().matrix(), Tbc.translation(), P[lm], ob["z"], ob["v"],
                       ob["coeff"], ob["s_lin"], theta, want_jacobians=True, want_ext=ext)
    e_ref = np.sqrt(((lin.r / vt.sigma_n) ** 2).sum(1))
    assert (e_ref > vt.huber).mean() > 0.3 and (e_ref <= vt.huber).any()    # both branches
    np.testing.assert_allclose(r, lin.r, rtol=0, atol=1e-13)
    np.testing.assert_allclose(depth, lin.depth, rtol=1e-14)
    np.testing.assert_allclose(e, e_ref, rtol=1e-12)
    F_ref = vt.rows_from(lin, e_ref, theta_free, ng)
    assert F.shape == F_ref.shape == (w.size, 2, 10 + ng)
    np.testing.assert_allclose(F, F_ref, rtol=0, atol=1e-12 * np.abs(F_ref).max())
    # cost-only: the same residuals, no rows
    r2, d2, e2, F2 = vt._kernel_rows(ob, slice(None), Rs, ps, Tbc, theta, P, False)
    assert F2.shape[0] == 0
    np.testing.assert_array_equal(e2, e)


def test_linearise_cost_counts_huber_and_points_behind():
    """The robust cost from the kernel's norms: quadratic inside the Huber threshold, linear
    outside, and BEHIND_CAMERA_COST per observation behind a camera (division by a zero or
    negative depth gives no error, only the penalty)."""
    rng = np.random.default_rng(8)
    ob, Rs, ps, Tbc, theta, P = _problem(rng, n=50, nt=1)
    vt = VisionTerm(CFG["vision"], 450.0, [], False)
    cost, _ = vt.linearise(ob, Rs, ps, Tbc, theta, P, 1, want_jac=False)
    _, depth, e, _ = vt._kernel_rows(ob, slice(None), Rs, ps, Tbc, theta, P, False)
    k = vt.huber
    assert (e > k).any() and (e <= k).any()
    expect = np.where(e <= k, 0.5 * e * e, k * e - 0.5 * k * k).sum() + BEHIND_CAMERA_COST * np.sum(depth < 1e-3)
    assert cost == pytest.approx(expect, rel=1e-12)
    # one observation's camera moved onto its point's plane: depth 0, a penalty, no exception
    i = 0
    f, l = ob["w"][i], ob["lm"][i]
    Rc = Rs[f] @ Tbc.rotation().matrix()
    pc = ps[f] + Rs[f] @ Tbc.translation()
    P2 = P.copy()
    d = Rc.T @ (P2[l] - pc)
    P2[l] -= Rc[:, 2] * (d[2] + 1.0)             # 1 m behind the camera
    c2, _ = vt.linearise(ob, Rs, ps, Tbc, theta, P2, 1, want_jac=False)
    _, depth, _, _ = vt._kernel_rows(ob, slice(None), Rs, ps, Tbc, theta, P2, False)
    assert depth[i] == pytest.approx(-1.0) and np.isfinite(c2)
    assert c2 > BEHIND_CAMERA_COST * int(np.sum(depth < 1e-3))
    P2[l] = pc                                   # on the camera centre: depth 0
    c3, _ = vt.linearise(ob, Rs, ps, Tbc, theta, P2, 1, want_jac=False)
    assert c3 >= BEHIND_CAMERA_COST


def test_so3_log_equals_scipy_at_every_angle():
    """kernels.so3_log against scipy's Rotation at random rotations, tiny ones (series
    branch), and angles near pi (the symmetric-part branch), both signs of the axis."""
    from scipy.spatial.transform import Rotation

    from vio.estimator.kernels import so3_log
    rng = np.random.default_rng(2)
    ax = rng.normal(size=(400, 3))
    ax /= np.linalg.norm(ax, axis=1)[:, None]
    ang = np.concatenate([rng.uniform(0, np.pi, 100), 10.0 ** rng.uniform(-12, -3, 100),
                          np.pi - 10.0 ** rng.uniform(-9, -1, 100), rng.uniform(2.9, np.pi, 100)])
    w = ax * ang[:, None]
    R = Rotation.from_rotvec(w).as_matrix()
    got = so3_log(R)
    np.testing.assert_allclose(got, Rotation.from_matrix(R).as_rotvec(), rtol=0, atol=1e-9)
    # the angle itself: to roundoff away from pi (near pi the axis sign is a convention)
    ok = ang < 3.0
    np.testing.assert_allclose(got[ok], w[ok], rtol=1e-9, atol=1e-15)
    assert np.array_equal(so3_log(np.eye(3)[None]), np.zeros((1, 3)))


def test_so3_exp_and_satellite_poses_equal_their_numpy_definitions():
    """kernels.so3_exp against scipy (random, tiny and near-zero angles), and the satellites'
    poses (kernels.satellite_poses, bridged_rotations) against the formulas written with
    numpy and scipy: delta = Log(dR_ac' R_a' R_c), u = f dR_bc delta, R_b = R_a dR_ab Exp(u),
    p_b = (1 - f) p_a + f p_c + R_a D + G, then the bias's first-order correction."""
    from scipy.spatial.transform import Rotation as Rot

    from vio.estimator.kernels import satellite_poses, so3_exp
    rng = np.random.default_rng(5)
    w = np.concatenate([rng.normal(size=(50, 3)), rng.normal(size=(50, 3)) * 1e-9, np.zeros((1, 3))])
    np.testing.assert_allclose(so3_exp(w), Rot.from_rotvec(w).as_matrix(), rtol=0, atol=1e-14)
    nW, S = 6, 9
    Rs = Rot.random(nW, random_state=1).as_matrix()
    ps = rng.normal(size=(nW, 3))
    pa = rng.integers(0, nW - 1, S)
    pc = pa + 1
    dR = Rot.random(S, random_state=2).as_matrix()
    dRc = dR @ Rot.from_rotvec(rng.normal(size=(S, 3)) * 0.3).as_matrix()
    D, G, f = rng.normal(size=(S, 3)), rng.normal(size=(S, 3)), rng.uniform(0.1, 0.9, S)
    Mb, bias_at, bias = rng.normal(size=(S, 6, 6)) * 0.1, rng.normal(size=(S, 6)) * 0.01, rng.normal(size=(nW, 6)) * 0.01
    for use in (False, True):
        Rb, pb = satellite_poses(Rs, ps, pa, pc, dR, dRc, D, G, f, Mb, bias_at, bias, use)
        for s in range(S):
            Ra, Rc = Rs[pa[s]], Rs[pc[s]]
            delta = Rot.from_matrix(dRc[s].T @ Ra.T @ Rc).as_rotvec()
            u = f[s] * (dR[s].T @ dRc[s]) @ delta
            R_ref = Ra @ dR[s] @ Rot.from_rotvec(u).as_matrix()
            p_ref = (1 - f[s]) * ps[pa[s]] + f[s] * ps[pc[s]] + Ra @ D[s] + G[s]
            if use:
                d = Mb[s] @ (bias[pa[s]] - bias_at[s])
                p_ref = p_ref + R_ref @ d[3:]
                R_ref = R_ref @ Rot.from_rotvec(d[:3]).as_matrix()
            np.testing.assert_allclose(Rb[s], R_ref, rtol=0, atol=1e-13)
            np.testing.assert_allclose(pb[s], p_ref, rtol=0, atol=1e-13)


def test_image_velocity_equals_the_numpy_chain_rule():
    """kernels.image_velocity (through predicted_image_velocity) against the same chain rule
    written with numpy arrays: d/dt pi(P_c), P_b = R' (P - p), dP_b = -om x P_b - R' v."""
    from vio.estimator.vision import predicted_image_velocity
    rng = np.random.default_rng(4)
    ob, Rs, ps, Tbc, theta, P = _problem(rng)
    ws, Pw = ob["w"], P[ob["lm"]]
    vw, om = rng.normal(size=(Rs.shape[0], 3)), rng.normal(scale=0.5, size=(Rs.shape[0], 3))
    Rbc, pbc = Tbc.rotation().matrix(), Tbc.translation()
    P_b = np.einsum("nji,nj->ni", Rs[ws], Pw - ps[ws])
    dPb = -np.cross(om[ws], P_b) - np.einsum("nji,nj->ni", Rs[ws], vw[ws])
    P_c, dPc = (P_b - pbc) @ Rbc, dPb @ Rbc
    ref = dPc[:, :2] / P_c[:, 2:3] - P_c[:, :2] * dPc[:, 2:3] / P_c[:, 2:3] ** 2
    got = predicted_image_velocity(ws, Pw, Rs, ps, vw, om, Tbc)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
