"""Compiled loops of the vision linearisation and of the satellites' poses (numba): the
per-observation and per-satellite work that numpy can only do as many small array
operations, each paying Python's overhead.

Why by hand: the vision's normal equations are a sum, per observation, of small products
mapped onto the window's 6-dim blocks (a satellite's observation lands on three). numpy did
it as a Python loop over frames and parts with a batched product each (about 1,000 small
array operations per call, 3-7 ms a window of up to 4,800 observations, with the box's
load; compiled 0.7-0.9 ms); no library forms block-sparse normal equations from
per-observation Jacobians with such maps (GTSAM's HessianFactor does per factor, with a
Python call each); nor SO(3)'s log, exp and right Jacobian for arrays of rotations at
a few microseconds a call (scipy's Rotation: ~100 us for 40; gtsam: one call per matrix).
Each function is held to a definition: tests/test_kernels.py (the numpy and scipy forms it
replaced), tests/test_satellites.py (the dense chain rule, GTSAM's prediction, numerical
derivatives) and tests/test_estimator_parts.py (the frames' gates).

Compiled once per checkout (numba's cache, next to this file): the first run or test of a
fresh clone pays for it (~25 CPU-s on a busy 2-core box: a 170 s run took 62 CPU-s cold,
33-37 warm)."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def mapped_normal_equations(F, w, lm, nL, ng, nW, nF, blk, Ms, own):
    """The vision blocks from whitened rows F (n, 2, K = 10 + ng) = [J_pose | J_glob | J_point
    | r] of observations in frame order (frame w, landmark lm), each frame's pose Jacobian
    mapped onto the blocks blk[q, f] (-1: none) by Ms[q, f] (6x6; own[q, f]: the identity)
    for each part q. Returns (Bt (D, 3, nL), Hxx (D, D), gx (D,), Hll (nL, 3, 3), gl (nL, 3))
    with D = 6 nW + ng, as VisionTerm.normal_equations."""
    n = F.shape[0]
    K = F.shape[2]
    P = blk.shape[0]
    D = 6 * nW + ng
    c0 = 6 + ng                      # first point column
    nx = 7 + ng                      # [pose | glob | r]
    # (adding into a landmark-major array and transposing at the end measured no faster)
    Bt = np.zeros((D, 3, nL))
    OLs = np.zeros((nL, 3, K))
    HB = np.zeros((nW, nW, 6, 6))
    Hg = np.zeros((nW, 6, ng))
    gp = np.zeros((nW, 6))
    G = np.zeros((ng + 1, ng + 1))
    OL = np.zeros((3, K))
    O = np.zeros((nx, nx))
    x0 = np.zeros(nx)
    x1 = np.zeros(nx)
    MO = np.zeros((6, 7 + ng))
    T3 = np.zeros((3, 6))
    i = 0
    for f in range(nF):
        if i >= n or w[i] != f:
            continue
        O[:, :] = 0.0
        while i < n and w[i] == f:
            l = lm[i]
            # OL = J_point' [J_pose | J_glob | J_point | r] of this observation
            for p in range(3):
                for k in range(K):
                    OL[p, k] = F[i, 0, c0 + p] * F[i, 0, k] + F[i, 1, c0 + p] * F[i, 1, k]
                    OLs[l, p, k] += OL[p, k]
            for q in range(P):
                b = blk[q, f]
                if b < 0:
                    continue
                if own[q, f]:
                    for c in range(6):
                        for p in range(3):
                            Bt[6 * b + c, p, l] += OL[p, c]
                else:
                    # OL[:, :6] M, summed over j in the same order as a dot product would,
                    # with the inner loop over c (contiguous in M: vectorised)
                    for p in range(3):
                        for c in range(6):
                            T3[p, c] = 0.0
                        for j in range(6):
                            a_ = OL[p, j]
                            for c in range(6):
                                T3[p, c] += a_ * Ms[q, f, j, c]
                    for c in range(6):
                        for p in range(3):
                            Bt[6 * b + c, p, l] += T3[p, c]
            # the frame's normal equations of [J_pose | J_glob | r], both rows at once and the
            # whole square (a loop the compiler vectorises: 15 % of this function against
            # the upper triangle row by row); (O + row 0) + row 1 as before, bit for bit
            for a in range(6 + ng):
                x0[a] = F[i, 0, a]
                x1[a] = F[i, 1, a]
            x0[6 + ng] = F[i, 0, 9 + ng]
            x1[6 + ng] = F[i, 1, 9 + ng]
            for a in range(nx):
                xa0 = x0[a]
                xa1 = x1[a]
                for b2 in range(nx):
                    O[a, b2] = O[a, b2] + xa0 * x0[b2] + xa1 * x1[b2]
            i += 1
        # carried onto the blocks: M1' Hff M2 for every two parts, M1' Hfg, M1' gf (a few
        # frames' worth of 6x6 products: no shortcut for M = I, which is exact anyway)
        for q1 in range(P):
            b1 = blk[q1, f]
            if b1 < 0:
                continue
            # MO = M1' [Hff | Hfg | gf]
            for a in range(6):
                for c in range(7 + ng):
                    s = 0.0
                    for j in range(6):
                        s += Ms[q1, f, j, a] * O[j, c]
                    MO[a, c] = s
            for q2 in range(P):
                b2 = blk[q2, f]
                if b2 < 0:
                    continue
                for a in range(6):
                    for c in range(6):
                        s = 0.0
                        for j in range(6):
                            s += MO[a, j] * Ms[q2, f, j, c]
                        HB[b1, b2, a, c] += s
            for a in range(6):
                for e in range(ng):
                    Hg[b1, a, e] += MO[a, 6 + e]
                gp[b1, a] -= MO[a, 6 + ng]
        for a in range(ng + 1):
            for c in range(ng + 1):
                G[a, c] += O[6 + a, 6 + c]
    Hxx = np.zeros((D, D))
    gx = np.zeros(D)
    P6 = 6 * nW
    for b1 in range(nW):
        for b2 in range(nW):
            for a in range(6):
                for c in range(6):
                    Hxx[6 * b1 + a, 6 * b2 + c] = HB[b1, b2, a, c]
        for a in range(6):
            gx[6 * b1 + a] = gp[b1, a]
            for e in range(ng):
                Hxx[6 * b1 + a, P6 + e] = Hg[b1, a, e]
                Hxx[P6 + e, 6 * b1 + a] = Hg[b1, a, e]
    for a in range(ng):
        gx[P6 + a] = -G[a, ng]
        for c in range(ng):
            Hxx[P6 + a, P6 + c] = G[a, c]
    Hll = np.empty((nL, 3, 3))
    gl = np.empty((nL, 3))
    for l in range(nL):
        for p in range(3):
            gl[l, p] = -OLs[l, p, 9 + ng]
            for c in range(3):
                Hll[l, p, c] = OLs[l, p, c0 + c]
            for e in range(ng):
                Bt[P6 + e, p, l] = OLs[l, p, 6 + e]
    return Bt, Hxx, gx, Hll, gl


@njit(cache=True, nogil=True, error_model="numpy")
def whitened_rows(Rs, ps, w, R_bc, p_bc, P, lm, z, v, coeff, s_lin, theta, sigma_n, huber,
                  want_jac, theta_free, ext):
    """vio.factors.reprojection's residual and Jacobians of every observation (frame w,
    landmark lm; body poses Rs, ps by frame, points P by landmark), whitened by sigma_n and
    Huber-weighted (threshold huber on the whitened norm), fused into the rows VisionTerm.
    linearise builds: F (n, 2, 10 + ng) = sqrt(weight)/sigma_n [J_pose | J_theta (zero unless
    theta_free) | J_ext (if ext) | J_point | r], ng = n_theta (+ 6). Returns (r (n, 2)
    unwhitened, depth (n,), e (n,) whitened norms, F (or an empty array without want_jac))."""
    n = w.shape[0]
    nt = theta.shape[0]
    ng = nt + (6 if ext else 0)
    K = 10 + ng
    r = np.empty((n, 2))
    depth = np.empty(n)
    e = np.empty(n)
    F = np.empty((n if want_jac else 0, 2, K))
    Pb = np.empty(3)
    Pc = np.empty(3)
    J = np.empty((2, 3))
    for i in range(n):
        f = w[i]
        l = lm[i]
        # P_b = R_wb' (P_w - p_wb), P_c = R_bc' (P_b - p_bc)
        for a in range(3):
            s = 0.0
            for b in range(3):
                s += Rs[f, b, a] * (P[l, b] - ps[f, b])
            Pb[a] = s
        for a in range(3):
            s = 0.0
            for b in range(3):
                s += R_bc[b, a] * (Pb[b] - p_bc[b])
            Pc[a] = s
        zc = Pc[2]
        iz = 1.0 / zc
        x = Pc[0] * iz
        y = Pc[1] * iz
        sh = -s_lin[i]
        for k in range(nt):
            sh += coeff[i, k] * theta[k]
        r0 = x - z[i, 0] + sh * v[i, 0]
        r1 = y - z[i, 1] + sh * v[i, 1]
        r[i, 0] = r0
        r[i, 1] = r1
        depth[i] = zc
        en = np.sqrt(r0 * r0 + r1 * r1) / sigma_n
        e[i] = en
        if not want_jac:
            continue
        wt = 1.0 if en <= huber else huber / max(en, 1e-12)
        sw = np.sqrt(wt) / sigma_n
        # d r / d P_b rows: iz (R_bc[:, k] - proj_k R_bc[:, 2])
        for b in range(3):
            J[0, b] = iz * (R_bc[b, 0] - x * R_bc[b, 2])
            J[1, b] = iz * (R_bc[b, 1] - y * R_bc[b, 2])
        for q in range(2):
            a0, a1, a2 = J[q, 0], J[q, 1], J[q, 2]
            # rotation: row a times [P_b]x = a x P_b; translation: -a
            F[i, q, 0] = sw * (a1 * Pb[2] - a2 * Pb[1])
            F[i, q, 1] = sw * (a2 * Pb[0] - a0 * Pb[2])
            F[i, q, 2] = sw * (a0 * Pb[1] - a1 * Pb[0])
            F[i, q, 3] = -sw * a0
            F[i, q, 4] = -sw * a1
            F[i, q, 5] = -sw * a2
            vq = v[i, q]
            for k in range(nt):
                F[i, q, 6 + k] = sw * vq * coeff[i, k] if theta_free else 0.0
            # the point: row a times R_wb'
            for b in range(3):
                F[i, q, 6 + ng + b] = sw * (Rs[f, b, 0] * a0 + Rs[f, b, 1] * a1 + Rs[f, b, 2] * a2)
            F[i, q, 9 + ng] = sw * (r0 if q == 0 else r1)
        if ext:
            # d pi / d P_c rows, times [P_c]x (rotation) and -I (lever arm)
            j00, j02 = iz, -x * iz
            j11, j12 = iz, -y * iz
            o = 6 + nt
            F[i, 0, o + 0] = sw * (-j02 * Pc[1])
            F[i, 0, o + 1] = sw * (j02 * Pc[0] - j00 * Pc[2])
            F[i, 0, o + 2] = sw * (j00 * Pc[1])
            F[i, 0, o + 3] = -sw * j00
            F[i, 0, o + 4] = 0.0
            F[i, 0, o + 5] = -sw * j02
            F[i, 1, o + 0] = sw * (j11 * Pc[2] - j12 * Pc[1])
            F[i, 1, o + 1] = sw * (j12 * Pc[0])
            F[i, 1, o + 2] = sw * (-j11 * Pc[0])
            F[i, 1, o + 3] = 0.0
            F[i, 1, o + 4] = -sw * j11
            F[i, 1, o + 5] = -sw * j12
    return r, depth, e, F


@njit(cache=True, nogil=True, error_model="numpy")
def chol_whiten(Bt3, A):
    """(ok, Li (L, 3, 3), W (D, 3, L)): Li = U^-1 of the closed-form Cholesky factors A = U U'
    (U lower) of the landmark blocks, and W = B U^-T (column m of landmark l: sum_k
    B[:, k, l] Li[l, m, k]), so that B A^-1 B' = W W'. ok False (and W unset) when a block
    is not positive definite. One pass, where numpy made seven (D, L) temporaries."""
    L = A.shape[0]
    D = Bt3.shape[0]
    Li = np.zeros((L, 3, 3))
    W = np.empty((D, 3, L))
    for l in range(L):
        a, b, c = A[l, 0, 0], A[l, 0, 1], A[l, 0, 2]
        d, e, f = A[l, 1, 1], A[l, 1, 2], A[l, 2, 2]
        if not a > 0:
            return False, Li, W
        u00 = np.sqrt(a)
        u10, u20 = b / u00, c / u00
        p11 = d - u10 * u10
        if not p11 > 0:
            return False, Li, W
        u11 = np.sqrt(p11)
        u21 = (e - u20 * u10) / u11
        p22 = f - u20 * u20 - u21 * u21
        if not p22 > 0:
            return False, Li, W
        u22 = np.sqrt(p22)
        Li[l, 0, 0] = 1.0 / u00
        Li[l, 1, 1] = 1.0 / u11
        Li[l, 2, 2] = 1.0 / u22
        Li[l, 1, 0] = -u10 * Li[l, 0, 0] * Li[l, 1, 1]
        Li[l, 2, 1] = -u21 * Li[l, 1, 1] * Li[l, 2, 2]
        Li[l, 2, 0] = -(u20 * Li[l, 0, 0] + u21 * Li[l, 1, 0]) * Li[l, 2, 2]
    for i in range(D):
        for l in range(L):
            b0, b1, b2 = Bt3[i, 0, l], Bt3[i, 1, l], Bt3[i, 2, l]
            W[i, 0, l] = b0 * Li[l, 0, 0]
            W[i, 1, l] = b0 * Li[l, 1, 0] + b1 * Li[l, 1, 1]
            W[i, 2, l] = b0 * Li[l, 2, 0] + b1 * Li[l, 2, 1] + b2 * Li[l, 2, 2]
    return True, Li, W


@njit(cache=True, nogil=True)
def minus_upper_symmetric(H, S):
    """H - S with S given by its upper triangle (BLAS syrk's output), as a full matrix."""
    D = H.shape[0]
    out = np.empty((D, D))
    for i in range(D):
        for j in range(D):
            out[i, j] = H[i, j] - (S[i, j] if i <= j else S[j, i])
    return out


@njit(cache=True, nogil=True)
def _log_one(R, out):
    """The SO(3) logarithm of one rotation matrix R (3, 3) into out (3,) (so3_log)."""
    wx = 0.5 * (R[2, 1] - R[1, 2])
    wy = 0.5 * (R[0, 2] - R[2, 0])
    wz = 0.5 * (R[1, 0] - R[0, 1])
    sn = np.sqrt(wx * wx + wy * wy + wz * wz)            # sin(theta)
    cs = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    th = np.arctan2(sn, cs)
    if cs > -0.99:
        # theta / sin(theta), by its series below 1e-4 rad (relative error < 1e-17)
        k = 1.0 + th * th / 6.0 if th < 1e-4 else th / sn
        out[0], out[1], out[2] = k * wx, k * wy, k * wz
    else:
        # R + R' - (tr - 1) I = 2 (1 - cos) a a': the column of the largest diagonal
        d0 = R[0, 0] - cs
        d1 = R[1, 1] - cs
        d2 = R[2, 2] - cs
        j = 0 if (d0 >= d1 and d0 >= d2) else (1 if d1 >= d2 else 2)
        a = np.empty(3)
        for i in range(3):
            a[i] = 0.5 * (R[i, j] + R[j, i]) - (cs if i == j else 0.0)
        nrm = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        # the sign from the skew part (sin(theta) a), which is still resolved here
        sg = 1.0 if a[0] * wx + a[1] * wy + a[2] * wz >= 0.0 else -1.0
        for i in range(3):
            out[i] = sg * th * a[i] / nrm


@njit(cache=True, nogil=True)
def so3_log(R):
    """Rotation vectors (S, 3) of rotation matrices R (S, 3, 3) (the SO(3) logarithm, as
    scipy's Rotation.from_matrix(R).as_rotvec() for orthonormal R). By hand because the
    satellites ask it for ~40 matrices at a time thousands of times a run: scipy's
    conversion measured 134 us a call for 40 matrices, this 2 us. The angle from
    atan2(|skew|, (trace - 1) / 2), accurate at every angle; near pi, where the skew part
    vanishes, the axis from the symmetric part's largest diagonal column."""
    S = R.shape[0]
    out = np.empty((S, 3))
    for s in range(S):
        _log_one(R[s], out[s])
    return out


@njit(cache=True, nogil=True)
def _eye_aK_bK2(wx, wy, wz, t2, a, b, out):
    """out (3, 3) = I + a K + b K^2 for K = [w]x (K^2 = w w' - |w|^2 I, t2 = |w|^2): the form
    of Exp and of the right Jacobian."""
    out[0, 0] = 1.0 + b * (wx * wx - t2)
    out[1, 1] = 1.0 + b * (wy * wy - t2)
    out[2, 2] = 1.0 + b * (wz * wz - t2)
    out[0, 1] = -a * wz + b * wx * wy
    out[1, 0] = a * wz + b * wx * wy
    out[0, 2] = a * wy + b * wx * wz
    out[2, 0] = -a * wy + b * wx * wz
    out[1, 2] = -a * wx + b * wy * wz
    out[2, 1] = a * wx + b * wy * wz


@njit(cache=True, nogil=True)
def _exp_one(wx, wy, wz, out):
    """Rodrigues' formula: out (3, 3) = Exp([wx, wy, wz]) (below 1e-8 rad, I + K + K^2 / 2)."""
    th = np.sqrt(wx * wx + wy * wy + wz * wz)
    if th < 1e-8:
        a, b = 1.0, 0.5
    else:
        a, b = np.sin(th) / th, (1.0 - np.cos(th)) / (th * th)
    _eye_aK_bK2(wx, wy, wz, th * th, a, b, out)


@njit(cache=True, nogil=True)
def so3_exp(w):
    """Rotation matrices (S, 3, 3) of rotation vectors w (S, 3) (Rodrigues)."""
    out = np.empty((w.shape[0], 3, 3))
    for s in range(w.shape[0]):
        _exp_one(w[s, 0], w[s, 1], w[s, 2], out[s])
    return out


@njit(cache=True, nogil=True)
def _mul(A, B, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True, nogil=True)
def _tmul(A, B, out):
    """out = A' B."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]


@njit(cache=True, nogil=True, error_model="numpy")
def bridged_rotations(dR, dRc, f, Ra, Rc):
    """(R_b (S,3,3), u (S,3), delta (S,3)) of S satellites (satellites.bridged_rotations says
    what and why): delta = Log(dR_ac' R_a' R_c), u = f dR_bc delta with dR_bc = dR_ab' dR_ac,
    R_b = R_a dR_ab Exp(u). Compiled: the satellites' poses are asked for at every cost and
    linearisation of a solve (numpy's ~15 batched small products a call were 6 % of a run)."""
    S = f.shape[0]
    Rb = np.empty((S, 3, 3))
    u = np.empty((S, 3))
    delta = np.empty((S, 3))
    M1 = np.empty((3, 3))
    M2 = np.empty((3, 3))
    Eu = np.empty((3, 3))
    for s in range(S):
        _mul(Ra[s], dRc[s], M1)                  # R_a dR_ac
        _tmul(M1, Rc[s], M2)                     # (R_a dR_ac)' R_c = dR_ac' R_a' R_c
        _log_one(M2, delta[s])
        _tmul(dR[s], dRc[s], M1)                 # dR_bc
        for i in range(3):
            u[s, i] = f[s] * (M1[i, 0] * delta[s, 0] + M1[i, 1] * delta[s, 1] + M1[i, 2] * delta[s, 2])
        _exp_one(u[s, 0], u[s, 1], u[s, 2], Eu)
        _mul(Ra[s], dR[s], M1)
        _mul(M1, Eu, Rb[s])
    return Rb, u, delta


@njit(cache=True, nogil=True)
def _jr_one(wx, wy, wz, inverse, out):
    """SO(3)'s right Jacobian Jr(w) (Exp(w + d) = Exp(w) Exp(Jr d)), or its inverse, into
    out (3, 3): I + a K + b K^2 with K = [w]x (series below 1e-5 rad)."""
    th = np.sqrt(wx * wx + wy * wy + wz * wz)
    small = th < 1e-5
    if inverse:
        a = 0.5
        b = 1.0 / 12.0 if small else 1.0 / (th * th) - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))
    else:
        a = -0.5 if small else -(1.0 - np.cos(th)) / (th * th)
        b = 1.0 / 6.0 if small else (th - np.sin(th)) / (th * th * th)
    _eye_aK_bK2(wx, wy, wz, th * th, a, b, out)


@njit(cache=True, nogil=True, error_model="numpy")
def pose_maps(dR, dRc, D, f, Ra, Rc):
    """(M_a, M_c) (S, 6, 6) of S satellites (satellites.pose_maps says what): with R_b, u,
    delta of bridged_rotations and K = f Jr(u) dR_bc Jr^-1(delta),
    M_a = [[R_b' R_a - K R_c' R_a, 0], [-R_b' R_a [D]x, (1 - f) R_b' R_a]],
    M_c = [[K, 0], [0, f R_b' R_c]]."""
    S = f.shape[0]
    Rb, u, delta = bridged_rotations(dR, dRc, f, Ra, Rc)
    Ma = np.zeros((S, 6, 6))
    Mc = np.zeros((S, 6, 6))
    A = np.empty((3, 3))
    Bm = np.empty((3, 3))
    Cm = np.empty((3, 3))
    J1 = np.empty((3, 3))
    J2 = np.empty((3, 3))
    for s in range(S):
        _tmul(Rb[s], Ra[s], A)                   # R_b' R_a
        _tmul(dR[s], dRc[s], Bm)                 # dR_bc
        _jr_one(u[s, 0], u[s, 1], u[s, 2], False, J1)
        _mul(J1, Bm, Cm)
        _jr_one(delta[s, 0], delta[s, 1], delta[s, 2], True, J2)
        _mul(Cm, J2, J1)                         # Jr(u) dR_bc Jr^-1(delta)
        _tmul(Rc[s], Ra[s], Bm)                  # R_c' R_a
        _mul(J1, Bm, Cm)                         # (K / f) R_c' R_a
        _tmul(Rb[s], Rc[s], Bm)                  # R_b' R_c
        dx, dy, dz = D[s, 0], D[s, 1], D[s, 2]
        for i in range(3):
            # -R_b' R_a [D]x, column by column
            Ma[s, 3 + i, 0] = -(A[i, 1] * dz - A[i, 2] * dy)
            Ma[s, 3 + i, 1] = -(-A[i, 0] * dz + A[i, 2] * dx)
            Ma[s, 3 + i, 2] = -(A[i, 0] * dy - A[i, 1] * dx)
            for j in range(3):
                Ma[s, i, j] = A[i, j] - f[s] * Cm[i, j]
                Ma[s, 3 + i, 3 + j] = (1.0 - f[s]) * A[i, j]
                Mc[s, i, j] = f[s] * J1[i, j]
                Mc[s, 3 + i, 3 + j] = f[s] * Bm[i, j]
    return Ma, Mc


@njit(cache=True, nogil=True, error_model="numpy")
def satellite_poses(Rs, ps, pa, pc, dR, dRc, D, G, f, Mb, bias_at, bias, use_bias):
    """The satellites' body poses (R (S,3,3), p (S,3)) from the window slots' (Rs, ps) and,
    with use_bias, the first-order correction for their parent's bias now (bias (nW, 6)):
    d = Mb (bias[pa] - bias_at), p += R d_trans, R <- R Exp(d_rot) (satellites.frame_poses)."""
    S = f.shape[0]
    Rb, _, _ = bridged_rotations(dR, dRc, f, Rs[pa], Rs[pc])
    pb = np.empty((S, 3))
    d = np.empty(6)
    E = np.empty((3, 3))
    R0 = np.empty((3, 3))
    for s in range(S):
        a, c = pa[s], pc[s]
        for i in range(3):
            pb[s, i] = ((1.0 - f[s]) * ps[a, i] + f[s] * ps[c, i] + G[s, i]
                        + Rs[a, i, 0] * D[s, 0] + Rs[a, i, 1] * D[s, 1] + Rs[a, i, 2] * D[s, 2])
        if use_bias:
            for i in range(6):
                acc = 0.0
                for j in range(6):
                    acc += Mb[s, i, j] * (bias[a, j] - bias_at[s, j])
                d[i] = acc
            for i in range(3):
                pb[s, i] += Rb[s, i, 0] * d[3] + Rb[s, i, 1] * d[4] + Rb[s, i, 2] * d[5]
            _exp_one(d[0], d[1], d[2], E)
            R0[:, :] = Rb[s]
            _mul(R0, E, Rb[s])
    return Rb, pb


@njit(cache=True, nogil=True, error_model="numpy")
def image_velocity(ws, P_w, Rs, ps, vw, om, R_bc, p_bc):
    """vio.estimator.vision.predicted_image_velocity per observation (frame ws, world point
    P_w): d/dt pi(P_c) for the body moving at vw (world) and turning at om (body), in one
    pass (numpy: eight (n, 3) temporaries and two gathers; 1.71 against 0.19 ms for 10,000
    observations of 50 frames)."""
    n = ws.shape[0]
    out = np.empty((n, 2))
    Pb = np.empty(3)
    dPb = np.empty(3)
    for i in range(n):
        f = ws[i]
        for a in range(3):
            s = 0.0
            t = 0.0
            for b in range(3):
                s += Rs[f, b, a] * (P_w[i, b] - ps[f, b])
                t += Rs[f, b, a] * vw[f, b]
            Pb[a] = s
            dPb[a] = -t
        # - om x P_b
        dPb[0] -= om[f, 1] * Pb[2] - om[f, 2] * Pb[1]
        dPb[1] -= om[f, 2] * Pb[0] - om[f, 0] * Pb[2]
        dPb[2] -= om[f, 0] * Pb[1] - om[f, 1] * Pb[0]
        c0 = c1 = c2 = 0.0
        d0 = d1 = d2 = 0.0
        for b in range(3):
            q = Pb[b] - p_bc[b]
            c0 += R_bc[b, 0] * q
            c1 += R_bc[b, 1] * q
            c2 += R_bc[b, 2] * q
            d0 += R_bc[b, 0] * dPb[b]
            d1 += R_bc[b, 1] * dPb[b]
            d2 += R_bc[b, 2] * dPb[b]
        iz = 1.0 / c2
        out[i, 0] = d0 * iz - c0 * d2 * iz * iz
        out[i, 1] = d1 * iz - c1 * d2 * iz * iz
    return out


@njit(cache=True, nogil=True)
def frame_spreads(w, e2, chi2_median):
    """Per observation, its frame's residual spread: the median of the frame's e2 over
    chi2_median, at least 1 (1 for a frame with a NaN), for observations in frame order (w
    non-decreasing: each frame one run). VisionTerm.frame_gates; its sort of the whole
    window (numpy's lexsort, ~1 ms a call) was 2 % of a run."""
    n = w.shape[0]
    out = np.empty(n)
    i = 0
    while i < n:
        j = i
        nan = False
        while j < n and w[j] == w[i]:
            if np.isnan(e2[j]):
                nan = True
            j += 1
        sp = 1.0
        if not nan:
            sp = np.median(e2[i:j]) / chi2_median
            if not sp > 1.0:
                sp = 1.0
        out[i:j] = sp
        i = j
    return out
