"""Satellite frames: frames that are no keyframe but whose observations stay in the window.

A frame that leaves the window as no keyframe (vio.estimator.keyframes) used to take its
observations with it (VINS-Mono's second-newest marginalisation). On gentle motion most
frames are such frames (a 1.0 m/s slalom keeps ~1 frame in 6), and td's information is in
the image motion of every frame: the Cramer-Rao bound of td (vio bound) on a 1.0 m/s
slalom was 0.67 ms with every frame's observations and 3.5 s landmarks, 1.31 ms with the
keyframes' only (the window's structure then; its run's sigma 1.05 ms).

A satellite keeps its observations without becoming a state: its pose is the IMU's, given
the two window frames around it, a (the keyframe before) and c (the frame after):

    R_b = R_a dR_ab Exp(f dR_bc delta),   delta = Log(dR_ac^T R_a^T R_c)
    p_b = (1 - f) p_a + f p_c + R_a (dp_ab - f dp_ac) + 1/2 g t (t - T)

with the preintegrated deltas dR, dp from a's instant to b's (t) and to c's (T), f = t / T.
The position is p_b = p_a + v_a t + 1/2 g t^2 + R_a dp_ab with a's velocity eliminated
through c's position; the rotation is bridged the same way: the gyro's disagreement with the
window over a -> c (delta) is shared out by the time fraction (bridged_rotations). So no
velocity dims are needed (the vision system keeps its layout: the pose
dims of the window slots plus the global dims) and nothing estimated is frozen in it: an
earlier version took the relative pose from the estimate when the frame was dropped, and
on motion starts that froze the estimate's own millimetres of error - td's whole signal at
1 m/s is 1 mm per ms - into every satellite: td 6 sigma off at 6 s. Each satellite
observation's pose Jacobian is mapped onto its two frames' (FrameMap).

Why the rotation is bridged: the gyro's error from a is a random walk plus a bias error's
ramp, and the window's R_c knows where it ended; R_a dR_ab alone carried all of it into b.
With keyframes 3x further apart (1.5 s) the walk alone reaches 2e-4 rad at b, what 0.4 ms
of td turns the image by at 0.5 rad/s, shared by every satellite of the interval: td took it
up. Measured on a 1.0 m/s slalom motion start (30 s, keyframes 3x apart, IMU noise only and
no pixel noise, 6 seeds): td error RMS 0.58 ms unbridged (0.40 without satellites), 0.38
bridged; with pixel noise only 0.32, and with neither 0.00005 ms (the model is exact).

The IMU's remaining noise given both parents is left out by default: a satellite's pose is
taken as exact given them. Measured before the bridge on a 1.0 m/s slalom (MEMS noise, gyro
1.7e-4 rad/s/sqrt(Hz)): the IMU pins a satellite's rotation relative to a 8x better than
its 150 tracks do (information 2.3e8 against 3e7 per rad^2), its position ~1000x; modelled
(noise_cov, a 6-dim pose error per satellite with that covariance, a nuisance of the vision
system eliminated after the landmarks, VisionTerm.eliminate_landmarks;
window.satellites_imu_noise) td's sigma moved 0.38 -> 0.37 ms with keyframes 3x apart, at
6.5x the CPU, and the error did not move (+0.64 -> +0.60, +0.83 -> +0.84 ms on two seeds of
the IMU-noise-only case above: independent errors per satellite are not the shared walk).
The ratio goes as 1 / the gyro density squared: for a noisier IMU the nuisance is there.

Keyframes further apart while satellites are made (window.satellites_kf_factor, kf_parallax_px
and kf_max_interval_s x it once satellites are made) span the window over more time at the
same state count. Unbridged, td's sigma fell with it (1.0 m/s slalom motion starts, 30 s,
x 1 / 2 / 3 / 4: 0.69 / 0.47 / 0.38 / 0.32 ms) but the errors did not follow (NEES 1.0 /
2.7 / 1.0 / 3.1, errors mostly of one sign). Bridged (10 seeds): x1 |td err| 0.53 ms, sigma
0.71, NEES 0.91; x3 0.29 ms, sigma 0.50, NEES 0.42; x4 0.29 ms, sigma 0.48 (6 seeds). The terms
follow a's bias (refreshed when it moves) and the instants (re-preintegrated at a re-cut);
when c is dropped, the satellites hanging on it hang on the frame after it; a satellite
leaves the window with a (marginalised with it, with a's chunks). Not across an IMU gap,
and not in the first window.start_span_s after an initialisation (the core's gate: there
they pulled td, 2.5-3 sigma on motion starts, td NEES 2.03 from static starts; the cause
is not understood, and not the unbridged rotation: bridged and without this gate, td NEES
2.28 on 10 static-start figure-8s, 1.35 with it).

Owns: the satellite records and the frame -> slot maps. Must not touch: values, factors,
the prior (the core passes poses, biases and preintegrations in)."""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import NamedTuple

import gtsam
import numpy as np
import scipy.linalg

from . import kernels as _k
from .window import Keyframe


@dataclass
class Satellite:
    kf: Keyframe            # the frame: its observations, chunks, time coefficients
    a: int                  # the keyframe before it (its rotation's parent)
    c: int                  # the window frame after it
    pim_ab: object          # preintegrations from a's instant to b's and to c's
    pim_ac: object
    gravity: np.ndarray
    f: float = 0.0          # t / T: b's time fraction from a to c
    dR: np.ndarray = None   # dR_ab: the IMU's rotation from a to b (b's rotation is R_a dR_ab bridged, pose)
    dRc: np.ndarray = None  # dR_ac: ... from a to c
    D: np.ndarray = None    # dp_ab - f dp_ac (a's body frame)
    G: np.ndarray = None    # 1/2 g t (t - T) (world)
    dV: np.ndarray = None   # dv_ab (a's body frame)
    t: float = 0.0
    bias_at: np.ndarray = None   # the bias (gtsam order [accel, gyro]) these terms are at
    Mb: np.ndarray = None   # d pose_b / d bias_a (6 x 6, see refresh)
    info: np.ndarray = None  # information (6 x 6) of its pose's IMU noise (noise_info), own tangent

    def __deepcopy__(self, memo):
        """A snapshot's copy (Estimator.snapshot): the frame copied; the preintegrations
        shared (GTSAM objects, replaced and never changed in place)."""
        new = object.__new__(Satellite)         # (copy.copy's reduce protocol: ~3x the time)
        new.__dict__.update(self.__dict__)
        new.kf = copy.deepcopy(self.kf, memo)
        return new

    @staticmethod
    def make(kf: Keyframe, a: int, c: int, pim_ab, pim_ac, gravity, bias) -> "Satellite":
        s = Satellite(kf, a, c, pim_ab, pim_ac, np.asarray(gravity, float))
        s.refresh(bias)
        return s

    def _terms(self, bias):
        """(dR_ab, dR_ac, D, dV) at a bias (GTSAM's bias-corrected prediction from an identity state:
        p_j = p_i + v_i dt + 1/2 g dt^2 + R_i dp, v_j = v_i + g dt + R_i dv)."""
        g = self.gravity
        nav = gtsam.NavState()
        pb = self.pim_ab.predict(nav, bias)
        pc = self.pim_ac.predict(nav, bias)
        t, T = self.pim_ab.deltaTij(), self.pim_ac.deltaTij()
        f = float(t / max(T, 1e-9))
        dp_ab = np.asarray(pb.position()) - 0.5 * g * t * t
        dp_ac = np.asarray(pc.position()) - 0.5 * g * T * T
        return (pb.attitude().matrix(), pc.attitude().matrix(), dp_ab - f * dp_ac,
                np.asarray(pb.velocity()) - g * t)

    def refresh(self, bias):
        """The IMU terms at a's bias now, and Mb: the satellite's pose perturbation (its own
        tangent [rot, trans]) per unit change of a's bias (gtsam order [accel, gyro]), from
        the preintegrations' bias derivatives (bias_derivatives). Why the bias is a variable here:
        the satellites are the IMU's, and a poorly known bias bends them by millimetres
        (0.1 m/s^2 over a 0.5 s interval: 3 mm) - held fixed, the solve cannot learn it
        from them and td, 1 mm per ms at 1 m/s, took it up instead (a 1.0 m/s slalom's motion
        start: td 4 ms, 3.5 sigma, off at 8 s)."""
        t, T = self.pim_ab.deltaTij(), self.pim_ac.deltaTij()
        self.t = t
        self.f = float(t / max(T, 1e-9))
        self.G = 0.5 * self.gravity * t * (t - T)
        self.dR, self.dRc, self.D, self.dV = self._terms(bias)
        self.bias_at = np.asarray(bias.vector(), float)
        Jb, Jc = bias_derivatives(self.pim_ab), bias_derivatives(self.pim_ac)
        # the bridge (pose): R_b = R_a dR_ab Exp(f dR_bc delta), delta = Log(dR_ac^T R_a^T R_c);
        # a bias change turns dR_ab by m_ab and dR_ac by m_ac, so delta by -m_ac (to first
        # order in delta, which is the IMU's disagreement with the window, ~1e-4 rad)
        Mb = np.empty((6, 6))
        Mb[:3] = Jb[:3] - self.f * (self.dR.T @ self.dRc) @ Jc[:3]
        Mb[3:] = self.dR.T @ (Jb[3:6] - self.f * Jc[3:6])      # R_b^T R_a dD
        self.Mb = Mb
        self.info = None

    def noise_info(self) -> np.ndarray:
        """The information of its pose's IMU noise (noise_cov), computed when first asked
        for after a refresh."""
        if self.info is None:
            self.info = np.linalg.inv(noise_cov(self.pim_ab, self.pim_ac))
        return self.info

    def pose(self, Ra, pa, Rc, pc):
        """(R_b, p_b) from the parents' rotations R_a, R_c and positions p_a, p_c
        (bridged_rotations)."""
        Rb = bridged_rotations(self.dR[None], self.dRc[None], np.array([self.f]), Ra[None], Rc[None])[0][0]
        return Rb, (1 - self.f) * pa + self.f * pc + Ra @ self.D + self.G

    def maps(self, Ra, Rc):
        """(M_a, M_c), 6x6 each: the satellite's pose perturbation (GTSAM tangent [rot,
        trans], T <- T Exp(d)) from its parents' perturbations, d_b = M_a d_a + M_c d_c
        (pose_maps for this one satellite)."""
        Ma, Mc = pose_maps(self.dR[None], self.dRc[None], self.D[None], np.array([self.f]), Ra[None], Rc[None])
        return Ma[0], Mc[0]


# preintegrations whose bias derivatives bias_derivatives keeps (the satellites of one
# keyframe interval share their a -> c; each is refreshed at every drop and bias move)
BIAS_DERIVATIVE_CACHE = 128
# bias steps of those forward differences [accel, gyro] (the position and velocity are linear
# in the bias, the rotation to O(step): ~1e-4 of its derivative at these)
BIAS_DERIVATIVE_STEP = (1e-3,) * 3 + (1e-4,) * 3
_bias_der: dict = {}


def bias_derivatives(pim) -> np.ndarray:
    """(9, 6): the derivatives of a preintegration's bias-corrected prediction from an identity
    state per unit bias (gtsam order [accel, gyro]) at its own bias: rows [the rotation's
    right perturbation (dR -> dR Exp(m)), dp, dv] (a's frame; gravity's terms do not depend
    on the bias). GTSAM's correction is linear in the bias change (xi = xi0 + J (b - b_hat)
    for xi = [theta, dp, dv], the tangent preintegration; tests/test_satellites.py checks
    it), so the dp and dv rows are exact and the rotation's, Jr(theta) J_theta, is taken at
    b_hat (within the bias moves a refresh follows, SAT_BIAS_REFRESH, it changes by ~1e-4 of
    itself). The wheel does not expose the preintegration's bias Jacobians, so they are read
    off its predictions, once per preintegration (preintegrations are shared and never
    changed in place): before, every refresh differenced two predictions at six biases
    (refreshes were ~5 % of a 170 s run under the profiler)."""
    hit = _bias_der.get(id(pim))
    if hit is not None and hit[0] is pim:
        return hit[1]
    b0 = np.asarray(pim.biasHatVector(), float)
    nav = gtsam.NavState()
    s0 = pim.predict(nav, gtsam.imuBias.ConstantBias(b0[:3], b0[3:]))
    R0t = s0.attitude().matrix().T
    p0, v0 = np.asarray(s0.position()), np.asarray(s0.velocity())
    J = np.empty((9, 6))
    for k, eps in enumerate(BIAS_DERIVATIVE_STEP):
        bk = b0.copy()
        bk[k] += eps
        sk = pim.predict(nav, gtsam.imuBias.ConstantBias(bk[:3], bk[3:]))
        J[:3, k] = gtsam.Rot3.Logmap(gtsam.Rot3(R0t @ sk.attitude().matrix())) / eps
        J[3:6, k] = (np.asarray(sk.position()) - p0) / eps
        J[6:9, k] = (np.asarray(sk.velocity()) - v0) / eps
    if len(_bias_der) >= BIAS_DERIVATIVE_CACHE:
        del _bias_der[next(iter(_bias_der))]
    _bias_der[id(pim)] = (pim, J)
    return J


# floors of a satellite's IMU noise (rad, m): its information stays finite on noise-free data
NOISE_FLOOR = (1e-6, 1e-6)


def noise_cov(pim_ab, pim_ac) -> np.ndarray:
    """The covariance (6 x 6, the satellite's own tangent [rot, trans]) of its pose error
    from the IMU's white noise, given its parents' states: R_b errs by dR_ab's error less f
    times dR_ac's (the bridge, pose: the a -> c disagreement is shared out by the time
    fraction); p_b by R_a (e_p,ab - f e_p,ac), the position errors of the two preintegrations
    (a's velocity is eliminated through p_c, so the error of dp_ac enters).

    From GTSAM's own preintegration covariances (the estimator's noise model): the wheel's
    preintegration is the tangent kind, its covariance is over [theta, p, v] with theta the
    rotation vector of dR (Exp(theta + d) = Exp(theta) Exp(Jr d)) and p, v in a's frame
    (checked against Monte Carlo in tests/test_satellites.py). The errors of the two
    preintegrations share their first t seconds: with the left error phi (dR -> Exp(phi) dR)
    and dp, dv in a's frame, the a -> c error is the a -> b error carried over b -> c:
    phi_ac = phi, dv_ac = dv - [dv_ac - dv_ab]x phi, dp_ac = dp + (T - t) dv - [dp_ac - dp_ab -
    dv_ab (T - t)]x phi (plus b -> c's own, independent). GTSAM has no cross-covariance of two
    preintegrations, so it is written here. The noise within the a -> c IMU factor is
    correlated with this and is taken as independent of it."""
    t, T = pim_ab.deltaTij(), pim_ac.deltaTij()
    f = float(t / max(T, 1e-9))
    dR_ab, dR_ac = pim_ab.deltaRij(), pim_ac.deltaRij()

    def left(pim, dR):
        C = pim.preintMeasCov()[:9, :9]
        Lm = np.eye(9)
        Lm[:3, :3] = dR.matrix() @ gtsam.Rot3.ExpmapDerivative(gtsam.Rot3.Logmap(dR))
        return Lm @ C @ Lm.T

    Sx, Sy = left(pim_ab, dR_ab), left(pim_ac, dR_ac)
    dp_ab, dv_ab = np.asarray(pim_ab.deltaPij()), np.asarray(pim_ab.deltaVij())
    dp_ac, dv_ac = np.asarray(pim_ac.deltaPij()), np.asarray(pim_ac.deltaVij())
    Phi = np.eye(9)                                   # [phi, p, v]: d(a->c error) / d(a->b error)
    Phi[3:6, :3] = -gtsam.SO3.Hat(dp_ac - dp_ab - dv_ab * (T - t))
    Phi[3:6, 6:9] = (T - t) * np.eye(3)
    Phi[6:9, :3] = -gtsam.SO3.Hat(dv_ac - dv_ab)
    Sxy = Sx @ Phi.T                                  # cov(a->b error, a->c error)
    Ex = np.zeros((6, 9))
    Ex[:3, :3] = Ex[3:, 3:6] = np.eye(3)
    Ey = np.zeros((6, 9))
    Ey[:3, :3] = Ey[3:, 3:6] = f * np.eye(3)        # the bridged rotation, like the position
    Ce = Ex @ Sx @ Ex.T + Ey @ Sy @ Ey.T - Ex @ Sxy @ Ey.T - Ey @ Sxy.T @ Ex.T
    Rt = np.kron(np.eye(2), dR_ab.matrix().T)         # a's frame -> b's tangent
    Ce = Rt @ Ce @ Rt.T
    Ce = 0.5 * (Ce + Ce.T)
    return Ce + np.diag([NOISE_FLOOR[0] ** 2] * 3 + [NOISE_FLOOR[1] ** 2] * 3)


def velocities(sats: list, Ra: np.ndarray, va: np.ndarray) -> np.ndarray:
    """(S, 3): each satellite's velocity from its keyframe a's rotation Ra (S, 3, 3) and
    velocity va (S, 3), the IMU's and unbridged (it only predicts image velocities):
    va + g t + Ra dV."""
    if not sats:
        return np.zeros((0, 3))
    g = np.array([s.gravity for s in sats], float).reshape(-1, 3)
    t = np.array([s.t for s in sats], float)
    dV = np.array([s.dV for s in sats], float).reshape(-1, 3)
    return va + g * t[:, None] + np.matmul(Ra, dV[:, :, None])[:, :, 0]


def bridged_rotations(dR, dRc, f, Ra, Rc):
    """(R_b (S,3,3), u (S,3), delta (S,3)) of S satellites: the IMU's rotation from a, with
    the IMU's disagreement with the window over a -> c shared out by the time fraction,

        delta = Log(dR_ac^T R_a^T R_c)        (c's frame: what the gyro got wrong over a -> c)
        R_b   = R_a dR_ab Exp(u),  u = f dR_bc delta

    Why: the gyro's error is a random walk plus the bias error's ramp from a; the window's
    R_c knows its end value, and a ramp or a walk pinned at both ends is f times it at b
    (the mean of a Brownian bridge). R_a dR_ab alone carries all of it: with keyframes 3x
    further apart (1.5 s) the gyro's walk alone, 2e-4 rad at b, is what 0.4 ms of td turns the
    image at 0.5 rad/s, and td took it up (IMU noise only, no pixel noise, 1.0 m/s slalom: td
    error RMS 0.58 ms, 0.40 without satellites). The position is bridged the same way
    already (a's velocity is eliminated through p_c)."""
    return _k.bridged_rotations(np.ascontiguousarray(dR, dtype=np.float64), np.ascontiguousarray(dRc, dtype=np.float64),
                                np.ascontiguousarray(f, dtype=np.float64), np.ascontiguousarray(Ra, dtype=np.float64),
                                np.ascontiguousarray(Rc, dtype=np.float64))


def pose_maps(dR, dRc, D, f, Ra, Rc):
    """Satellite.maps for S satellites at once ((S,3,3), (S,3,3), (S,3), (S,), (S,3,3), (S,3,3)).
    The rotation (bridged_rotations): R_a -> R_a Exp(w_a), R_c -> R_c Exp(w_c) move delta by
    Jr^-1(delta) (w_c - R_c^T R_a w_a) and R_b by w_b = R_b^T R_a w_a + Jr(u) f dR_bc d(delta).
    The position: dp_b = (1 - f) R_a r_a + f R_c r_c - R_a [D]x w_a, r_b = R_b^T dp_b."""
    f64 = np.float64
    return _k.pose_maps(*(np.ascontiguousarray(x, dtype=f64) for x in (dR, dRc, D, f, Ra, Rc)))


class FrameMap:
    """The observing frames of one solve (the window's keyframes and satellites, in time
    order) and how each frame's pose perturbation maps onto the vision's 6-dim blocks:
    d_frame = sum over its parts of M[f] d_block[s[f]]. The blocks are the slots' poses
    (0 .. n_slots-1) and, with satellites, the slots' biases (n_slots .. 2 n_slots-1).
    A keyframe has one part (its pose, M = I); a satellite three (a's pose, c's pose, a's
    bias). Projects the vision's frame-level normal equations onto the blocks (VisionTerm)."""

    def __init__(self, n_blocks: int, parts: list, nuisance=None):
        self.nW = int(n_blocks)
        self.parts = parts                      # [(block (nF,) or -1, M (nF, 6, 6))]
        self.sa = parts[0][0]
        self.nF = int(self.sa.size)
        self.sat = parts[1][0] >= 0 if len(parts) > 1 else np.zeros(self.nF, bool)
        # (first block, information (S, 6, 6)): blocks first .. first + S - 1 are the
        # satellites' pose errors (a fourth part, M = I), eliminated after the landmarks
        self.nuisance = nuisance

    def nuisance_dims(self, ng: int):
        """(x, s, Lam): the vision dims that stay (the slots' blocks and the ng global dims)
        and the nuisance dims, and the nuisance's prior information (block diagonal); None
        without nuisance."""
        if self.nuisance is None:
            return None
        b0, info = self.nuisance
        S = info.shape[0]
        D = 6 * self.nW + ng
        s = np.arange(6 * b0, 6 * (b0 + S))
        x = np.r_[0:6 * b0, 6 * (b0 + S):D]
        return x, s, scipy.linalg.block_diag(*info)

    def vec(self, x: np.ndarray) -> np.ndarray:
        """Frame-level pose vector (6 nF,) -> block-level (6 nW,): M^T x."""
        xf = x.reshape(self.nF, 6)
        out = np.zeros((self.nW, 6))
        for blk, M in self.parts:
            m = blk >= 0
            np.add.at(out, blk[m], np.einsum("fji,fj->fi", M[m], xf[m]))
        return out.ravel()

    def frame_mask(self, slot_mask: np.ndarray) -> np.ndarray:
        """Frames newer than the first slot of slot_mask (the newest slots): a keyframe
        whose slot is in it, a satellite whose first parent is."""
        return slot_mask[self.sa]


class Layout(NamedTuple):
    """The frames of a window with satellites, in time order, and the satellites' constants
    as arrays: computed once per change of the window (Estimator caches it), used by every
    frame_map / frame_poses of a solve."""
    frames: list
    kslot: np.ndarray        # (nF,) a frame's keyframe slot, or -1
    si: np.ndarray           # (nF,) a frame's satellite index, or -1
    pa: np.ndarray           # (S,) slots of each satellite's parents
    pc: np.ndarray
    dR: np.ndarray           # (S, 3, 3) dR_ab
    dRc: np.ndarray          # (S, 3, 3) dR_ac
    D: np.ndarray            # (S, 3)
    G: np.ndarray            # (S, 3)
    Mb: np.ndarray           # (S, 6, 6) d pose / d bias of a
    bias_at: np.ndarray      # (S, 6) the bias the terms are at
    f: np.ndarray            # (S,)
    n_slots: int
    info: np.ndarray | None  # (S, 6, 6) the satellites' IMU-noise information (None: exact)


def layout(window: list, sats: list, imu_noise: bool = True) -> Layout:
    items = [(kf.t_cam, kf.id, kf, w, -1) for w, kf in enumerate(window)]
    items += [(st.kf.t_cam, st.kf.id, st.kf, -1, j) for j, st in enumerate(sats)]
    items.sort(key=lambda x: (x[0], x[1]))
    slot = {kf.id: w for w, kf in enumerate(window)}
    return Layout([it[2] for it in items], np.array([it[3] for it in items], np.int64),
                  np.array([it[4] for it in items], np.int64),
                  np.array([slot[st.a] for st in sats], np.int64), np.array([slot[st.c] for st in sats], np.int64),
                  np.array([st.dR for st in sats]).reshape(-1, 3, 3), np.array([st.dRc for st in sats]).reshape(-1, 3, 3),
                  np.array([st.D for st in sats]).reshape(-1, 3),
                  np.array([st.G for st in sats]).reshape(-1, 3), np.array([st.Mb for st in sats]).reshape(-1, 6, 6),
                  np.array([st.bias_at for st in sats]).reshape(-1, 6), np.array([st.f for st in sats], float),
                  len(window), np.array([st.noise_info() for st in sats]).reshape(-1, 6, 6) if imu_noise and sats else None)


def frame_map(lay: Layout, Rs: np.ndarray) -> FrameMap:
    """The FrameMap of a layout; Rs the keyframes' body rotations. Satellite.maps for all
    satellites at once (one call per satellite and solve was 10 % of a run)."""
    kslot, si = lay.kslot, lay.si
    n = kslot.size
    nW = lay.n_slots
    sa = kslot.copy()
    A = np.zeros((n, 6, 6))
    A[kslot >= 0] = np.eye(6)
    S = lay.f.size
    if not S:
        return FrameMap(nW, [(sa, A)])
    sc = np.full(n, -1, np.int64)
    sb = np.full(n, -1, np.int64)
    C = np.zeros((n, 6, 6))
    Bm = np.zeros((n, 6, 6))
    Ma, Mc = pose_maps(lay.dR, lay.dRc, lay.D, lay.f, Rs[lay.pa], Rs[lay.pc])
    m = si >= 0
    sa[m], sc[m], sb[m] = lay.pa[si[m]], lay.pc[si[m]], nW + lay.pa[si[m]]
    A[m], C[m], Bm[m] = Ma[si[m]], Mc[si[m]], lay.Mb[si[m]]
    parts = [(sa, A), (sc, C), (sb, Bm)]
    if lay.info is None:
        return FrameMap(2 * nW, parts)
    sn = np.where(m, 2 * nW + si, -1)
    parts.append((sn, np.where(m[:, None, None], np.eye(6)[None], 0.0)))
    return FrameMap(2 * nW + S, parts, (2 * nW, lay.info))


def frame_poses(lay: Layout, Rs: np.ndarray, ps: np.ndarray, bias: np.ndarray | None = None):
    """(R (nF,3,3), p (nF,3)) of the frames' body poses (in the layout's order) from the
    keyframes' (Rs, ps) and biases (nW, 6; gtsam order [accel, gyro]): a satellite's terms
    are at the bias they were refreshed at, corrected to first order (Mb) for its
    keyframe's bias now, so that a solve's bias step moves the satellites as its linear
    model says."""
    kslot, si = lay.kslot, lay.si
    R = np.empty((kslot.size, 3, 3))
    p = np.empty((kslot.size, 3))
    k = kslot >= 0
    R[k], p[k] = Rs[kslot[k]], ps[kslot[k]]
    if lay.f.size:
        use = bias is not None
        Rb, pb = _k.satellite_poses(np.ascontiguousarray(Rs), np.ascontiguousarray(ps), lay.pa, lay.pc, lay.dR, lay.dRc,
                                    lay.D, lay.G, lay.f, lay.Mb, lay.bias_at,
                                    np.ascontiguousarray(bias, dtype=np.float64) if use else np.zeros((1, 6)), use)
        m = si >= 0
        R[m], p[m] = Rb[si[m]], pb[si[m]]
    return R, p
