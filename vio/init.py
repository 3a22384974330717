"""Initialisation of the visual-inertial state: gravity direction, gyro bias, velocity and
metric scale, before the sliding-window smoother starts.

Two entry points, both pure functions of arrays (no I/O, no configuration files, no graph of
the estimator):

* ``static_init``  - the sequence starts still: roll/pitch from the mean specific force, the
  gyro bias from the mean angular rate, velocity zero.
* ``motion_init``  - the sequence starts moving (VINS-Mono style, Qin & Shen 2018): an
  up-to-scale structure from motion over the first 10..20 frames (OpenCV essential matrix,
  triangulation, PnP; GTSAM bundle adjustment), the gyro bias from visual rotations against
  GTSAM-preintegrated IMU rotations, a linear alignment for body-frame velocities, gravity in
  the first camera frame and scale (VINS-Mono's LinearAlignment, re-parameterised so that the
  SfM positions are measurements rather than regressors, see ``_align``), a refinement of
  gravity on the sphere |g| = g_norm, a rotation of everything into a gravity-aligned world
  frame (z up, g_w = (0, 0, -g_norm), yaw of the first body frame 0, its position 0), and a
  short visual-inertial bundle adjustment (GTSAM ImuFactor + projection factors) that polishes
  poses, velocities, landmarks and the IMU bias (accel bias under a prior) together.

Neither function estimates the time offset (camera instants must already be in the IMU
clock: t_imu = t_cam + td) or the camera-IMU extrinsic (T_BS is taken as given). The static
initialisation returns ba = 0 (or its component along gravity); the accel bias from motion is
weakly observable over one second and comes out of the refinement close to its prior.
Both fail honestly: ``static_init`` returns None (with a reason when asked) and
``motion_init`` returns ``success=False`` and a one-sentence reason rather than a guess.

Frames: R_wb / p_wb is the body (IMU) frame in the world; T_BS is camera-to-body, so a point
p_c in the camera is p_b = R_BS p_c + t_BS in the body.
"""
from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np
import scipy.linalg
import scipy.optimize
from gtsam.symbol_shorthand import B, L, V, X
from scipy.spatial.transform import Rotation

from vio.datasets.types import ImuData
from vio.factors.imu import integrate_pieces, pieces as imu_pieces

log = logging.getLogger(__name__)

G_NORM = 9.81


# ----------------------------------------------------------------------------- results


@dataclass
class StaticInitResult:
    R_wb: np.ndarray            # (3,3) body in world, yaw = 0, world z up
    bg: np.ndarray              # (3,) rad/s, mean gyro over the still interval
    ba: np.ndarray              # (3,) m/s^2 guess (zero unless ba_along_gravity)
    v_w: np.ndarray             # (3,) zero
    g_w: np.ndarray             # (3,) (0, 0, -g_norm)
    accel_norm_mean: float      # m/s^2, mean |accel| over the interval
    accel_norm_std: float       # m/s^2, std of |accel| (the stillness statistic)
    gyro_std: float             # rad/s, max over axes of the per-axis std (stillness statistic)
    n_samples: int


@dataclass
class MotionInitResult:
    success: bool
    reason: str                                   # "ok" or why it refused
    frame_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    frame_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    R_wb: list = field(default_factory=list)      # per used frame, (3,3)
    p_wb: list = field(default_factory=list)      # per used frame, (3,) m, first = 0
    v_w: list = field(default_factory=list)       # per used frame, (3,) m/s
    scale: float = float("nan")                   # metres per SfM unit (|t_ref| = 1)
    scale_sigma: float = float("nan")             # 1-sigma of scale from the alignment LS
    bg: np.ndarray = field(default_factory=lambda: np.zeros(3))   # refined gyro bias, rad/s
    ba: np.ndarray = field(default_factory=lambda: np.zeros(3))   # not estimated: zero
    g_w: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -G_NORM]))
    landmarks: dict = field(default_factory=dict)  # track_id -> (3,) world point, m
    g_norm_unconstrained: float = float("nan")     # |g| of the first (free) alignment, m/s^2
    reprojection_rms_px: float = float("nan")      # after bundle adjustment, focal_px units
    ref_pair: tuple = ()                           # (0, j): the frames of the essential matrix
    parallax_px: float = float("nan")              # rotation-compensated median parallax
    linear_scale: float = float("nan")             # scale of the linear alignment alone
    refined: bool = False                          # visual-inertial BA applied
    td_shift_s: float = 0.0                        # found offset: IMU instants = frames + this
    td_shift_sigma_s: float = float("nan")         # its 1-sigma from the rotation alignment


# ----------------------------------------------------------------------------- helpers


def _ns_to_s(t_ns) -> float:
    return float(t_ns) * 1e-9


def _yaw(R: np.ndarray) -> float:
    """Yaw (about world z) of a ZYX Euler decomposition."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def _rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_aligning(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation R with R a/|a| = b/|b|."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # antiparallel: half turn about any axis orthogonal to a
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp)).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


def gravity_aligned_rotation(f_body: np.ndarray) -> np.ndarray:
    """R_wb with yaw 0 such that the specific force at rest f_body points along world +z
    (R_wb f/|f| = e_z), i.e. gravity g_w = (0, 0, -g)."""
    f = np.asarray(f_body, float) / np.linalg.norm(f_body)
    roll = np.arctan2(f[1], f[2])
    pitch = np.arctan2(-f[0], np.hypot(f[1], f[2]))
    return Rotation.from_euler("ZYX", [0.0, pitch, roll]).as_matrix()


def make_preint_params(g_norm: float = G_NORM, gyro_noise_density: float = 1.7e-4,
                       accel_noise_density: float = 2.0e-3) -> gtsam.PreintegrationParams:
    """GTSAM preintegration parameters, z-up navigation frame (gravity (0, 0, -g_norm))."""
    p = gtsam.PreintegrationParams.MakeSharedU(g_norm)
    p.setGyroscopeCovariance(np.eye(3) * gyro_noise_density ** 2)
    p.setAccelerometerCovariance(np.eye(3) * accel_noise_density ** 2)
    p.setIntegrationCovariance(np.eye(3) * 1e-10)
    return p


def preintegrate(imu: ImuData, t0_ns: int, t1_ns: int, params: gtsam.PreintegrationParams,
                 bg: np.ndarray, ba: np.ndarray | None = None
                 ) -> gtsam.PreintegratedImuMeasurements:
    """GTSAM preintegration of the IMU over [t0_ns, t1_ns] with bias (ba, bg) removed: the
    project's one scheme (vio.factors.imu.pieces + integrate_pieces, as the estimator's
    factors), on a time axis in seconds from t0_ns (nanosecond stamps keep their precision)."""
    if ba is None:
        ba = np.zeros(3)
    bias = gtsam.imuBias.ConstantBias(np.asarray(ba, float), np.asarray(bg, float))
    pim = gtsam.PreintegratedImuMeasurements(params, bias)
    t = imu.t_ns
    if t1_ns <= t0_ns:
        return pim
    if t0_ns < t[0] or t1_ns > t[-1]:
        raise ValueError("IMU does not cover the interval")
    i0 = int(np.searchsorted(t, t0_ns, side="right"))
    i1 = int(np.searchsorted(t, t1_ns, side="left"))
    lo, hi = max(i0 - 1, 0), min(i1 + 1, len(t))
    ts = (t[lo:hi] - t0_ns).astype(np.float64) * 1e-9
    dt, g, a = imu_pieces(ts, imu.gyro[lo:hi], imu.accel[lo:hi], 0.0, (t1_ns - t0_ns) * 1e-9)
    return integrate_pieces(pim, dt, g, a, bg, ba)


# ----------------------------------------------------------------------------- static


# Stillness. A parked platform is not a quiet one: rotors running on the ground or an idling
# engine shake the IMU at tens to hundreds of Hz (EuRoC V1_01 parked: std |a| 0.2-1.1 m/s^2,
# gyro std 0.01-0.08 rad/s per sample), while gravity and the biases only need the LOW
# frequencies to be constant. So stillness is decided on block means (BLOCK_S long): a
# vibration averages out of them, a motion does not. Their spread is compared with the white
# noise of a mean of m samples (STILL_K x sigma_d / sqrt(m)), never below a floor; the floors
# are what a parked MAV with its rotors running shows (V1_01, 0.1 s blocks: accel 0.03-0.10
# m/s^2, gyro 0.003-0.007 rad/s; in flight: accel 0.09-1.0, gyro 0.03-0.15). The vibration
# itself (the within-block spread) is deliberately not a reason to refuse. When the caller has
# image tracks, the features must not move either: the decisive test, since a slow, smooth
# motion can look quiet on an IMU, never in the image.
BLOCK_S = 0.1                    # s, length of one block mean (20 samples at 200 Hz)
STILL_K = 4.0                    # x the white-noise sigma of a block mean
ACC_LP_FLOOR = 0.12              # m/s^2, floor of the block-mean threshold (per axis)
GYRO_LP_FLOOR = 0.01             # rad/s, floor of the block-mean threshold (per axis)
ACC_NORM_TOL = 0.5               # m/s^2, | |mean accel| - g_norm | above this: not at rest
GYRO_BIAS_MAX = 0.2              # rad/s, |mean gyro| above this: turning slowly, not a bias
MIN_STILL_SAMPLES = 20           # [samples] fewer cannot be cut into blocks (0.1 s at 200 Hz)
FALLBACK_RATE_HZ = 200.0         # Hz, IMU rate assumed when all stamps are equal (span 0): only
                                 #   scales the noise threshold of that degenerate case
# (the image stillness threshold is the caller's: init.image_still_px of configs/default.yaml)

# Motion: the raw (PnP-only) structure is checked before the bundle adjustment, which costs
# most of the time; only a scale that is plainly unobservable (relative sigma above this in
# the linear alignment, itself pessimistic) is refused there.
PRECHECK_REL_SIGMA = 1.5
PRECHECK_NOISE_PX = 0.5          # px, optimistic position noise of a PnP pose (at the median
                                 #   depth, over sqrt(points)) in that pre-check
PRECHECK_G_FACTOR = 3.0          # x max_g_norm_error: the pre-check refuses only a clear failure
# ... and the visual-inertial refinement (a GTSAM Levenberg-Marquardt to convergence and its
# marginals, ~0.4 CPU-s, most of a refused try) is not run when the scale's relative sigma in
# its own graph at its starting point (the linear alignment) is above this x the gate (its
# start is where the Huber loss still down-weights: that sigma was 1.0-2.3 x the refined one).
# Measured on 25 motion starts (init_bench's 7 motion cases x 3 seeds, 3 more seeds of 30 %
# bad matches, OpenVINS's sequence; 155 refinements in 24 of them, 24 passed): the passing
# ones started at most 2.24 x their gate (0.67 -> 0.29 at the 0.3 gate; 1.6 x at the 0.1
# gate). With it, the initialisation of every one of them is the same to the bit (53
# refinements not run; the initialiser's part of a 30 s motion-start slalom 8.0 -> 5.5 s
# under the profiler).
PRECHECK_REFINE_FACTOR = 4.0
# Frames and points a motion initialisation needs: 4 frames (3 intervals: velocities,
# gravity and scale are over-determined), 8 points for a pose (PnP, the two-view solver with
# the gyro's rotation: RANSAC needs a margin over the 3-6 point minimal sets).
MOTION_MIN_FRAMES = 4
MIN_POSE_POINTS = 8
# OpenCV RANSAC (essential matrix, PnP) confidence and PnP iterations
RANSAC_CONFIDENCE = 0.999
RANSAC_ITERATIONS = 200
# the visual rotation of the reference pair may disagree with the gyro's by this much [deg]
# beyond what an uncorrected gyro bias (up to GYRO_BIAS_MAX) explains: track noise and the
# extrinsic's error
GYRO_AGREE_DEG = 5.0
# a frame-centre covariance from the reprojection RMS, when GTSAM has no marginals, uses at
# least this RMS [px] (a near-zero RMS of a small window is luck, not precision)
CENTRE_RMS_FLOOR_PX = 0.3
# a refined scale known better than this (relative sigma) in seconds of noisy data is a
# numerically singular posterior, not information (constant velocity: scale unobservable)
DEGENERATE_REL_SIGMA = 1e-3

# td_scan: the gyro orientation is integrated TD_SCAN_MARGIN_S beyond the searched range on
# each side (the interpolation at the ends needs samples past them); ranges wider than
# TD_COARSE_ABOVE_S are first scanned on a TD_COARSE_STEP_S grid, then finely within
# +-TD_FINE_HALF_S of its minimum (see td_scan); fewer than TD_SCAN_MIN_POINTS finite costs
# is no scan.
TD_SCAN_MARGIN_S = 0.02
TD_COARSE_ABOVE_S = 0.1
TD_COARSE_STEP_S = 0.01
TD_FINE_HALF_S = 0.015
TD_SCAN_MIN_POINTS = 5


def lowpass_spread(x: np.ndarray, t_ns: np.ndarray, block_s: float = BLOCK_S):
    """(per-axis std of the block means, per-axis within-block std, samples per block) of a
    signal x (N,3) sampled at t_ns, blocks of block_s seconds (at least 2 samples each)."""
    t = (t_ns - t_ns[0]) * 1e-9
    idx = np.floor(t / block_s).astype(np.int64)
    _, inv, cnt = np.unique(idx, return_inverse=True, return_counts=True)
    good = cnt[inv] >= 2
    if good.sum() < 4 or (cnt >= 2).sum() < 3:
        return np.full(3, np.inf), np.full(3, np.inf), 1.0
    inv, x = inv[good], x[good]
    nb = inv.max() + 1
    c = np.bincount(inv, minlength=nb).astype(float)
    keep = c > 0
    means = np.stack([np.bincount(inv, x[:, k], nb) for k in range(3)], 1)[keep] / c[keep, None]
    within = x - (np.stack([np.bincount(inv, x[:, k], nb) for k in range(3)], 1)
                  / np.maximum(c, 1)[:, None])[inv]
    return means.std(axis=0), within.std(axis=0), float(np.median(c[keep]))


def static_init(imu: ImuData, t0_ns: int, t1_ns: int, gyro_noise_density: float,
                accel_noise_density: float, g_norm: float = G_NORM,
                ba_along_gravity: bool = False, return_reason: bool = False,
                feature_motion_px: float | None = None,
                image_still_px: float | None = None):
    """Static initialisation over the IMU samples with t0_ns <= t <= t1_ns.

    Still when, with block means over BLOCK_S (see the comment above) and sigma_d the white
    noise per sample (density * sqrt(rate)):
      std(block means of accel) < max(STILL_K * sigma_d / sqrt(m), ACC_LP_FLOOR)   (per axis)
      std(block means of gyro)  < max(STILL_K * sigma_d / sqrt(m), GYRO_LP_FLOOR)
      | |mean accel| - g | < ACC_NORM_TOL,  |mean gyro| < GYRO_BIAS_MAX,
      and feature_motion_px (median feature displacement across the window, when the caller
      has tracks) < image_still_px (px, required with feature_motion_px: the config's
      init.image_still_px).
    Returns a StaticInitResult (R_wb with yaw 0 and world z up, bg = mean gyro, ba = 0 or,
    with ba_along_gravity, the residual (|mean a| - g) along the measured gravity direction:
    the accel bias component a still IMU can see; the horizontal components are absorbed by
    the tilt), or None when not still. With return_reason=True returns (result_or_None, reason)."""
    def refuse(reason):
        log.info("static_init refused: %s", reason)
        return (None, reason) if return_reason else None

    if feature_motion_px is not None and image_still_px is None:
        raise ValueError("static_init: feature_motion_px needs image_still_px (init.image_still_px)")
    sel = (imu.t_ns >= t0_ns) & (imu.t_ns <= t1_ns)
    n = int(sel.sum())
    if n < MIN_STILL_SAMPLES:
        return refuse(f"only {n} IMU samples in the interval (need {MIN_STILL_SAMPLES})")
    acc = imu.accel[sel]
    gyr = imu.gyro[sel]
    ts = imu.t_ns[sel]
    # the mean rate over the span: burst-stamped IMUs (equal stamps) have a zero median step
    span = float(ts[-1] - ts[0]) * 1e-9
    rate = (n - 1) / span if span > 0 else FALLBACK_RATE_HZ
    a_lp, a_in, m = lowpass_spread(acc, ts)
    g_lp, g_in, _ = lowpass_spread(gyr, ts)
    if not np.all(np.isfinite(a_lp)):
        # burst-stamped or too short to cut into blocks: raw spread against the noise
        a_lp, a_in, m = acc.std(axis=0), np.zeros(3), 1.0
        g_lp, g_in = gyr.std(axis=0), np.zeros(3)
    acc_thr = max(STILL_K * accel_noise_density * np.sqrt(rate) / np.sqrt(m), ACC_LP_FLOOR)
    gyr_thr = max(STILL_K * gyro_noise_density * np.sqrt(rate) / np.sqrt(m), GYRO_LP_FLOOR)
    acc_std = float(a_lp.max())
    gyr_std = float(g_lp.max())
    if acc_std >= acc_thr:
        return refuse(f"accelerometer not still: low-passed std {acc_std:.3f} m/s^2 "
                      f">= {acc_thr:.3f}")
    if gyr_std >= gyr_thr:
        return refuse(f"gyroscope not still: low-passed std {gyr_std:.4f} rad/s "
                      f">= {gyr_thr:.4f}")
    if feature_motion_px is not None and not feature_motion_px < image_still_px:
        return refuse(f"features move: median displacement {feature_motion_px:.1f} px "
                      f">= {image_still_px:.1f} px over the still window")
    a_mean = acc.mean(axis=0)
    an = np.linalg.norm(acc, axis=1)
    if abs(float(np.linalg.norm(a_mean)) - g_norm) >= ACC_NORM_TOL:
        return refuse(f"mean |a| = {np.linalg.norm(a_mean):.2f} m/s^2 is not gravity "
                      f"({g_norm:.2f}); accelerating steadily or wrong units")
    bg = gyr.mean(axis=0)
    if np.linalg.norm(bg) >= GYRO_BIAS_MAX:
        return refuse(f"mean gyro {np.linalg.norm(bg):.3f} rad/s is too large for a bias "
                      f"(turning slowly?)")
    R_wb = gravity_aligned_rotation(a_mean)
    ba = np.zeros(3)
    if ba_along_gravity:
        u = a_mean / np.linalg.norm(a_mean)
        ba = (float(np.linalg.norm(a_mean)) - g_norm) * u
    res = StaticInitResult(R_wb=R_wb, bg=bg, ba=ba, v_w=np.zeros(3),
                           g_w=np.array([0.0, 0.0, -g_norm]),
                           accel_norm_mean=float(an.mean()), accel_norm_std=float(an.std()),
                           gyro_std=float(gyr.std(axis=0).max()), n_samples=n)
    return (res, "ok") if return_reason else res


# ----------------------------------------------------------------------------- SfM


class _Refuse(Exception):
    pass


def _common(a_ids, b_ids):
    _, ia, ib = np.intersect1d(a_ids, b_ids, assume_unique=True, return_indices=True)
    return ia, ib


def _project(R_cw, t_cw, X):
    Xc = X @ R_cw.T + t_cw
    return Xc[:, :2] / Xc[:, 2:3], Xc[:, 2]


def _triangulate_pair(P0, P1, x0, x1):
    Xh = cv2.triangulatePoints(P0, P1, x0.T.astype(np.float64), x1.T.astype(np.float64))
    return (Xh[:3] / Xh[3]).T


def _sampson(R, t, x0h, x1h):
    """Sampson distances (normalised units) of the pairs (x0h, x1h) under E = [t]x R.
    (cv2.sampsonDistance takes one pair per call: this is the vectorised form.)"""
    E = _skew(t) @ R
    Ex0 = x0h @ E.T
    Etx1 = x1h @ E
    e = np.sum(x1h * Ex0, 1)
    return e / np.sqrt(Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
                       + 1e-300)


def _two_view_gyro(x0, x1, R0, thr, max_rot_rad, iterations=RANSAC_ITERATIONS, seed=0):
    """Relative pose (R, t unit, inlier mask) of two views whose rotation the gyro gives as R0
    (X_1 = R X_0 + t), for motion that is mostly rotation: a hand-held shake turns 3 rad/s
    and moves 2 cm, and there the essential matrix is degenerate (every point is an inlier of
    a wrong E, and its decomposition puts most points behind a camera). OpenCV has no
    known-rotation solver (cv2.findEssentialMat estimates all five DOF), hence this one.
    With R known the epipolar constraint is linear in t: t . ((R x0) x x1) = 0, so two points
    give t (RANSAC on the Sampson distance with gate thr); the rotation is then refined with
    t (robust least squares on the inliers' Sampson distances), by at most max_rot_rad from
    R0 (the gyro bias not yet estimated), and the sign of t is the one that puts most points
    in front of both cameras. None when no t is supported by MIN_POSE_POINTS points."""
    x0h = np.hstack([x0, np.ones((len(x0), 1))])
    x1h = np.hstack([x1, np.ones((len(x1), 1))])
    n = len(x0h)
    if n < MIN_POSE_POINTS:
        return None
    a = np.cross(x0h @ R0.T, x1h)                 # t . a_i = 0 for every inlier
    rng = np.random.default_rng(seed)
    best, best_n = None, 0
    for _ in range(iterations):
        i, j = rng.choice(n, 2, replace=False)
        t = np.cross(a[i], a[j])
        nt = np.linalg.norm(t)
        if nt < 1e-12:
            continue
        t /= nt
        k = int(np.sum(np.abs(_sampson(R0, t, x0h, x1h)) < thr))
        if k > best_n:
            best, best_n = t, k
    if best is None or best_n < MIN_POSE_POINTS:
        return None
    inl = np.abs(_sampson(R0, best, x0h, x1h)) < thr
    # refine rotation and translation direction together on the inliers (soft-l1 loss)
    t0 = np.linalg.svd(a[inl])[2][-1]
    t0 = t0 if t0 @ best >= 0 else -t0

    def unpack(z):
        R = Rotation.from_rotvec(z[:3]).as_matrix() @ R0
        t = t0 + z[3:]
        return R, t / np.linalg.norm(t)

    def resid(z):
        R, t = unpack(z)
        return np.r_[_sampson(R, t, x0h[inl], x1h[inl]) / thr, 10.0 * (t0 @ z[3:])]

    sol = scipy.optimize.least_squares(resid, np.zeros(6), loss="soft_l1", max_nfev=50)
    if np.linalg.norm(sol.x[:3]) <= max_rot_rad:
        R, t = unpack(sol.x)
    else:
        R, t = R0, t0
    inl = np.abs(_sampson(R, t, x0h, x1h)) < thr
    # sign of t by cheirality (depth of each point in both cameras)
    P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    votes = 0
    for s in (1.0, -1.0):
        X_ = _triangulate_pair(P0, np.hstack([R, s * t[:, None]]), x0[inl], x1[inl])
        front = int(np.sum((X_[:, 2] > 0) & ((X_ @ R.T)[:, 2] + s * t[2] > 0)))
        if front > votes:
            votes, sign = front, s
    if votes < MIN_POSE_POINTS:
        return None
    return R, sign * t, inl


class _SfM:
    """Up-to-scale structure from motion over a handful of frames in normalised coordinates.
    Poses are world(c0)-to-camera: x_c = R_cw X + t_cw."""

    def __init__(self, obs, focal_px, min_tri_angle_deg, reproj_px):
        self.obs = [(np.asarray(ids, np.int64), np.asarray(xy, np.float64)) for ids, xy in obs]
        self.index = [dict(zip(ids.tolist(), range(len(ids)))) for ids, _ in self.obs]
        self.n = len(obs)
        self.R = [None] * self.n
        self.t = [None] * self.n
        self.points: dict[int, np.ndarray] = {}
        # (frame, track id) observations rejected as outliers: a bad match spoils one
        # observation, not the track (with 30 % bad observations nearly every track of a
        # dozen frames has one, and dropping whole points left too few)
        self.excluded: set = set()
        self.f = focal_px
        self.min_cos = np.cos(np.deg2rad(min_tri_angle_deg))
        self.thr = reproj_px / focal_px

    def posed(self):
        return [k for k in range(self.n) if self.R[k] is not None]

    def triangulate_new(self):
        """Triangulate every untriangulated track seen in >= 2 posed frames, from its first
        and last posed observation (widest baseline), keeping points in front of both cameras
        with enough triangulation angle and small reprojection error."""
        posed = self.posed()
        seen: dict[int, list] = {}
        for k in posed:
            for tid in self.obs[k][0].tolist():
                if tid not in self.points:
                    seen.setdefault(tid, []).append(k)
        groups: dict[tuple, list] = {}
        for tid, ks in seen.items():
            if len(ks) >= 2:
                groups.setdefault((ks[0], ks[-1]), []).append(tid)
        for (a, b), tids in groups.items():
            xa = np.array([self.obs[a][1][self.index[a][t]] for t in tids])
            xb = np.array([self.obs[b][1][self.index[b][t]] for t in tids])
            Pa = np.hstack([self.R[a], self.t[a][:, None]])
            Pb = np.hstack([self.R[b], self.t[b][:, None]])
            Xw = _triangulate_pair(Pa, Pb, xa, xb)
            pa, za = _project(self.R[a], self.t[a], Xw)
            pb, zb = _project(self.R[b], self.t[b], Xw)
            ca = -self.R[a].T @ self.t[a]
            cb = -self.R[b].T @ self.t[b]
            da = Xw - ca
            db = Xw - cb
            cosang = np.sum(da * db, 1) / (np.linalg.norm(da, axis=1) * np.linalg.norm(db, axis=1)
                                           + 1e-300)
            ok = ((za > 0) & (zb > 0) & (cosang < self.min_cos)
                  & (np.linalg.norm(pa - xa, axis=1) < self.thr)
                  & (np.linalg.norm(pb - xb, axis=1) < self.thr) & np.all(np.isfinite(Xw), 1))
            for tid, X_, good in zip(tids, Xw, ok):
                if good:
                    self.points[tid] = X_

    def pnp(self, k, guess_k):
        ids, xy = self.obs[k]
        sel = [i for i, tid in enumerate(ids.tolist()) if tid in self.points]
        if len(sel) < MIN_POSE_POINTS:
            return False
        Xw = np.array([self.points[int(ids[i])] for i in sel])
        x = xy[sel]
        rvec0 = cv2.Rodrigues(self.R[guess_k])[0]
        tvec0 = self.t[guess_k].reshape(3, 1).copy()
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            Xw.reshape(-1, 1, 3), x.reshape(-1, 1, 2), np.eye(3), None, rvec0, tvec0,
            useExtrinsicGuess=True, iterationsCount=RANSAC_ITERATIONS, reprojectionError=self.thr,
            confidence=RANSAC_CONFIDENCE, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inl is None or len(inl) < MIN_POSE_POINTS:
            return False
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(Xw[inl].reshape(-1, 1, 3), x[inl].reshape(-1, 1, 2),
                                          np.eye(3), None, rvec, tvec)
        self.R[k] = cv2.Rodrigues(rvec)[0]
        self.t[k] = tvec.ravel()
        return True

    def bundle_adjust(self, ref_j, sigma_px=1.0, huber_k=1.345, max_iter=100):
        """GTSAM bundle adjustment of the posed cameras and the points (camera poses T_wc,
        GenericProjectionFactorCal3_S2 with unit intrinsics, Huber loss). Gauge: a tight prior
        on camera 0 and a unit-distance factor on the reference camera (the scale)."""
        K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
        base = gtsam.noiseModel.Isotropic.Sigma(2, sigma_px / self.f)
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k),
                                               base)
        graph = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        posed = self.posed()
        for k in posed:
            vals.insert(X(k), gtsam.Pose3(gtsam.Rot3(self.R[k].T), -self.R[k].T @ self.t[k]))
        used = set()
        for k in posed:
            ids, xy = self.obs[k]
            for i, tid in enumerate(ids.tolist()):
                if tid in self.points and (k, tid) not in self.excluded:
                    graph.add(gtsam.GenericProjectionFactorCal3_S2(
                        gtsam.Point2(*xy[i]), noise, X(k), L(tid), K))
                    used.add(tid)
        for tid in used:
            vals.insert(L(tid), gtsam.Point3(*self.points[tid]))
        graph.add(gtsam.PriorFactorPose3(X(0), vals.atPose3(X(0)),
                                         gtsam.noiseModel.Isotropic.Sigma(6, 1e-8)))
        d0 = float(np.linalg.norm(vals.atPose3(X(ref_j)).translation()))

        def unit_distance(this, v, H):
            # residual |t_ref| - d0: fixes the one scale degree of freedom of the gauge only
            # (a full Pose3 prior on the reference camera would also pin its direction)
            pose = v.atPose3(this.keys()[0])
            t = pose.translation()
            nt = np.linalg.norm(t)
            if H is not None:
                J = np.zeros((1, 6))
                J[0, 3:] = (t / nt) @ pose.rotation().matrix()   # Pose3 retract: t + R dt
                H[0] = J
            return np.array([nt - d0])

        # soft (sigma 1e-2 of the unit): scale has no other information, and a stiff
        # constraint on this curved function would force LM into tiny steps
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 1e-2), [X(ref_j)],
                                     unit_distance))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iter)
        params.setRelativeErrorTol(1e-6)
        params.setAbsoluteErrorTol(1e-12)
        params.setDiagonalDamping(True)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, vals, params)
        res = opt.optimize()
        log.debug("SfM BA: %d iterations, error %.3g -> %.3g", opt.iterations(),
                  graph.error(vals), opt.error())
        # back to exactly |c_ref| = d0 (the soft gauge lets it breathe a little)
        f = d0 / float(np.linalg.norm(res.atPose3(X(ref_j)).translation()))
        for k in posed:
            T = res.atPose3(X(k))
            Rwc = T.rotation().matrix()
            self.R[k] = Rwc.T
            self.t[k] = -Rwc.T @ (f * T.translation())
        for tid in used:
            self.points[tid] = f * np.asarray(res.atPoint3(L(tid)))
        if f != 1.0:
            res = gtsam.Values(res)
            for k in posed:
                T = res.atPose3(X(k))
                res.update(X(k), gtsam.Pose3(T.rotation(), f * T.translation()))
            for tid in used:
                res.update(L(tid), gtsam.Point3(*self.points[tid]))
        self._graph, self._values = graph, res
        return self.reprojection_errors()

    def centre_covariance(self, frames):
        """Joint covariance (3F x 3F, SfM units, c0 frame) of the camera centres of `frames`
        from the last bundle adjustment (gauge: camera 0 and the unit reference distance),
        or None when GTSAM cannot compute the marginals."""
        try:
            marg = gtsam.Marginals(self._graph, self._values)
            keys = gtsam.KeyVector([X(k) for k in frames])
            full = marg.jointMarginalCovariance(keys).fullMatrix()
        except RuntimeError:
            return None
        F = len(frames)
        Rs = [self._values.atPose3(X(k)).rotation().matrix() for k in frames]
        C = np.zeros((3 * F, 3 * F))
        for a in range(F):
            for b in range(F):
                blk = full[6 * a + 3:6 * a + 6, 6 * b + 3:6 * b + 6]   # Pose3: [rot, trans]
                C[3 * a:3 * a + 3, 3 * b:3 * b + 3] = Rs[a] @ blk @ Rs[b].T
        return C

    def reprojection_errors(self):
        """(frame, track_id, error in normalised units) for every observation of a point."""
        out = []
        for k in self.posed():
            ids, xy = self.obs[k]
            sel = [i for i, tid in enumerate(ids.tolist())
                   if tid in self.points and (k, tid) not in self.excluded]
            if not sel:
                continue
            Xw = np.array([self.points[int(ids[i])] for i in sel])
            p, z = _project(self.R[k], self.t[k], Xw)
            e = np.linalg.norm(p - xy[sel], axis=1)
            e[z <= 0] = np.inf
            out.extend((k, int(ids[i]), float(ei)) for i, ei in zip(sel, e))
        return out


# ----------------------------------------------------------------------------- motion


def _skew(v) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _so3_log(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_rotvec()


def motion_init(imu: ImuData, frame_t_ns: np.ndarray, obs: list, T_BS: np.ndarray,
                bg0: np.ndarray | None = None, g_norm: float = G_NORM, n_frames: int = 20,
                focal_px: float = 460.0, min_parallax_px: float = 20.0,
                min_features: int = 30, gyro_noise_density: float = 1.7e-4,
                accel_noise_density: float = 2.0e-3, max_g_norm_error: float = 1.0,
                max_scale_rel_sigma: float = 0.1, reproj_thresh_px: float = 3.0,
                min_tri_angle_deg: float = 0.5, refine: bool = True,
                ba_prior_sigma: float = 0.05, bg_prior_sigma: float = 0.1,
                td_search_s: float = 0.0) -> MotionInitResult:
    """Visual-inertial initialisation from motion over the first n_frames frames.

    imu          IMU samples (IMU clock) covering the frame instants.
    frame_t_ns   (M,) camera instants already in the IMU clock (t_cam + td).
    obs          M entries (track_ids (n,) int64, xy (n,2) undistorted normalised coords).
    T_BS         (4,4) camera-to-body.
    bg0          (3,) gyro bias guess, rad/s (zero when None).
    focal_px     focal length, px: converts the pixel thresholds below to normalised units.
    min_parallax_px  median rotation-compensated parallax (px) the reference pair needs.
    min_features     tracks a reference pair / the final structure needs at least.
    *_noise_density  IMU white-noise densities (rad/s/sqrt(Hz), m/s^2/sqrt(Hz)): weights of
                     the alignment least squares and the scale's sigma.
    max_g_norm_error  m/s^2; refuse when the free alignment's |g| is further from g_norm.
    max_scale_rel_sigma  refuse when sigma(scale)/scale from the alignment exceeds it.
    reproj_thresh_px  RANSAC / outlier gate, px.
    min_tri_angle_deg minimum triangulation angle of a new point, deg (0.5: the least parallax
                 accepted, 6 px at 460 px focal, is 0.75 deg; at 1 deg a hand-held shake left
                 5-20 points of the reference pair; the bundle adjustment refines them).
    refine       finish with a visual-inertial bundle adjustment (GTSAM ImuFactor +
                 reprojection factors) seeded by the linear alignment.
    ba_prior_sigma, bg_prior_sigma  m/s^2, rad/s: priors of that refinement on the accel
                 bias (about 0) and the gyro bias (about bg0).
    td_search_s  > 0: the frame instants may be off by up to this much (td not yet known):
                 the offset is searched by aligning the visual rotations with the gyro
                 (``_td_scan``) and the frames are shifted by it before the alignment; the
                 result's td_shift_s says by how much (t_imu = frame_t_ns + td_shift_s).

    Returns MotionInitResult; success False with a reason on too little parallax, too few
    features, a failed reconstruction or a poorly conditioned alignment."""
    bg0 = np.zeros(3) if bg0 is None else np.asarray(bg0, float).copy()
    m = min(int(n_frames), len(obs), len(frame_t_ns))
    if m < MOTION_MIN_FRAMES:
        return MotionInitResult(False, f"need at least {MOTION_MIN_FRAMES} frames, got {m}")
    frame_t_ns = np.asarray(frame_t_ns, np.int64)[:m]
    obs = obs[:m]
    if frame_t_ns[0] < imu.t_ns[0] or frame_t_ns[-1] > imu.t_ns[-1]:
        return MotionInitResult(False, "IMU samples do not cover the initialisation frames")
    if np.any(np.diff(frame_t_ns) <= 0):
        return MotionInitResult(False, "frame instants are not strictly increasing")
    try:
        return _motion_init(imu, frame_t_ns, obs, np.asarray(T_BS, float), bg0, g_norm,
                            focal_px, min_parallax_px, min_features, gyro_noise_density,
                            accel_noise_density, max_g_norm_error, max_scale_rel_sigma,
                            reproj_thresh_px, min_tri_angle_deg, refine, ba_prior_sigma,
                            bg_prior_sigma, float(td_search_s))
    except _Refuse as e:
        log.info("motion_init refused: %s", e)
        return MotionInitResult(False, str(e))


def _motion_init(imu, frame_t_ns, obs, T_BS, bg0, g_norm, focal_px, min_parallax_px,
                 min_features, gyro_nd, accel_nd, max_g_norm_error, max_scale_rel_sigma,
                 reproj_px, min_tri_angle_deg, refine, ba_prior_sigma,
                 bg_prior_sigma, td_search_s=0.0) -> MotionInitResult:
    m = len(frame_t_ns)
    R_bc = T_BS[:3, :3]
    p_bc = T_BS[:3, 3]
    params = make_preint_params(g_norm, gyro_nd, accel_nd)

    def preint_all(bg):
        return [preintegrate(imu, int(frame_t_ns[k]), int(frame_t_ns[k + 1]), params, bg)
                for k in range(m - 1)]

    # --- 1. reference pair: frame 0 and the frame with the largest median parallax after
    # removing the gyro-predicted rotation (parallax from rotation alone carries no depth).
    pims = preint_all(bg0)
    R_b0_bk = [np.eye(3)]
    for p in pims:
        R_b0_bk.append(R_b0_bk[-1] @ p.deltaRij().matrix())
    ids0, xy0 = obs[0]
    ids0 = np.asarray(ids0, np.int64)
    best = (-1.0, -1, 0)
    for k in range(1, m):
        ia, ib = _common(ids0, np.asarray(obs[k][0], np.int64))
        if len(ia) < min_features:
            continue
        R_ck_c0 = R_bc.T @ R_b0_bk[k].T @ R_bc
        b0 = np.hstack([xy0[ia], np.ones((len(ia), 1))]) @ R_ck_c0.T
        pred = b0[:, :2] / b0[:, 2:3]
        par = float(np.median(np.linalg.norm(pred - np.asarray(obs[k][1])[ib], axis=1)))
        par_px = par * focal_px
        if par_px > best[0]:
            best = (par_px, k, len(ia))
    par_px, j, _ = best
    if j < 0:
        raise _Refuse(f"too few features: no frame shares {min_features} tracks with frame 0")
    if par_px < min_parallax_px:
        raise _Refuse(f"too little parallax: best rotation-compensated median parallax "
                      f"{par_px:.1f} px < {min_parallax_px:.0f} px (pure rotation or standing?)")

    # --- 2. relative pose of the pair (OpenCV, normalised coordinates: K = I)
    sfm = _SfM(obs, focal_px, min_tri_angle_deg, reproj_px)
    ia, ib = _common(ids0, np.asarray(obs[j][0], np.int64))
    x0 = np.ascontiguousarray(xy0[ia], np.float64)
    xj = np.ascontiguousarray(np.asarray(obs[j][1])[ib], np.float64)
    thr = reproj_px / focal_px
    # an uncorrected gyro bias (up to GYRO_BIAS_MAX, estimated only later) turns the gyro's
    # rotation by up to GYRO_BIAS_MAX * dt: that much disagreement is allowed, not more
    tol = GYRO_AGREE_DEG + np.rad2deg(GYRO_BIAS_MAX * (frame_t_ns[j] - frame_t_ns[0]) * 1e-9)
    R_gyro = R_bc.T @ R_b0_bk[j].T @ R_bc    # X_cj = R X_c0 + t, rotation from the gyro
    refusal = None
    E, mask = cv2.findEssentialMat(x0, xj, np.eye(3), method=cv2.RANSAC, prob=RANSAC_CONFIDENCE,
                                   threshold=thr)
    if E is None or E.shape[0] < 3:
        refusal = "essential matrix estimation failed"
    else:
        n_good, R, t, _ = cv2.recoverPose(E[:3], x0, xj, np.eye(3), mask=mask.copy())
        # sanity: the visual relative rotation must agree with the gyro (bias error allowed)
        ang = np.rad2deg(np.linalg.norm(_so3_log(R.T @ R_gyro)))
        if n_good < min_features:
            refusal = (f"too few features: {n_good} inliers of the essential matrix "
                       f"(need {min_features})")
        elif ang > tol:
            refusal = (f"visual rotation disagrees with the gyro by {ang:.1f} deg "
                       f"(> {tol:.1f} deg): wrong extrinsic rotation or bad tracks")
    if refusal is not None:
        # mostly rotation (a hand-held shake): the essential matrix is degenerate there, the
        # pose with the gyro's rotation is not
        two = _two_view_gyro(x0, xj, R_gyro, thr, np.deg2rad(tol))
        if two is None or int(two[2].sum()) < min_features:
            raise _Refuse(refusal)
        R, t, _ = two
        log.info("reference pair from the gyro's rotation (%s)", refusal)
    sfm.R[0], sfm.t[0] = np.eye(3), np.zeros(3)
    sfm.R[j], sfm.t[j] = R, t.ravel() / np.linalg.norm(t)
    sfm.triangulate_new()
    if len(sfm.points) < min_features:
        raise _Refuse(f"too few features: {len(sfm.points)} points triangulated from the "
                      f"reference pair (need {min_features})")

    # --- 3. the other frames by PnP, outward from the pair, re-triangulating as we go
    for k in list(range(1, j)) + list(range(j + 1, m)):
        if sfm.pnp(k, max(p for p in sfm.posed() if p < k)):
            sfm.triangulate_new()
    posed = sfm.posed()
    if 0 not in posed or len(posed) < MOTION_MIN_FRAMES:
        raise _Refuse(f"reconstruction failed: only {len(posed)} frames posed")

    # --- 4. early conditioning check on the raw SfM (PnP poses, isotropic, optimistic
    # position noise: 0.5 px at the median depth over sqrt(points)); bundle adjustment costs
    # most of the time, and an unobservable scale stays unobservable after it. Only a clear
    # failure (3x the gate) is refused here.
    tk = frame_t_ns[posed]
    R_c0_b = [sfm.R[k].T @ R_bc.T for k in posed]
    pbar_c = [-sfm.R[k].T @ sfm.t[k] for k in posed]
    bg = _gyro_bias(imu, tk, R_c0_b, bg0)
    depth = float(np.median(np.linalg.norm(np.array(list(sfm.points.values())), axis=1)))
    sig0 = PRECHECK_NOISE_PX / focal_px * depth / np.sqrt(len(sfm.points))
    try:
        pre = _align(imu, tk, R_c0_b, pbar_c, np.eye(3 * (len(posed) - 1)) * sig0 ** 2, params,
                     bg, p_bc, g_norm, ba_prior_sigma, PRECHECK_G_FACTOR * max_g_norm_error)
    except _Refuse:
        pre = None
    if pre is not None and pre["s_sigma"] / pre["s"] > PRECHECK_REL_SIGMA:
        raise _Refuse(f"poor conditioning (before bundle adjustment): scale relative sigma "
                      f"{pre['s_sigma'] / pre['s']:.2f} > {PRECHECK_REL_SIGMA}; "
                      f"too little acceleration")

    # --- 5. bundle adjustment; drop gross outliers, adjust again
    errs = sfm.bundle_adjust(j)
    bad = [(k, tid) for k, tid, e in errs if e > reproj_px / focal_px]
    if bad:
        sfm.excluded.update(bad)
        # a point left with fewer than 2 good observations is not constrained any more
        good = Counter(tid for k, tid, e in errs if (k, tid) not in sfm.excluded)
        for tid in [t for t in sfm.points if good[t] < 2]:
            sfm.points.pop(tid, None)
        errs = sfm.bundle_adjust(j)
    if len(sfm.points) < min_features:
        raise _Refuse(f"too few features: {len(sfm.points)} landmarks after bundle adjustment")
    e = np.array([x for _, _, x in errs])
    rms_px = float(np.sqrt(np.mean(e[np.isfinite(e)] ** 2)) * focal_px)
    n = len(posed)
    R_c0_b = [sfm.R[k].T @ R_bc.T for k in posed]     # body rotations in c0
    pbar_c = [-sfm.R[k].T @ sfm.t[k] for k in posed]  # camera centres in c0, SfM units

    # --- 6. time offset (when unknown), gyro bias from the adjusted rotations, then the
    # alignment with the bundle adjustment's joint covariance of the camera centres. A td
    # error lags the camera's rotation behind the body's: at 1 rad/s, 12 ms tilt the
    # gravity seen through the camera by 0.7 deg, a 0.12 m/s^2 error in the acceleration
    # that pins scale; so td is found first, from rotations alone (no scale involved).
    td_shift, td_sigma = 0.0, float("nan")
    if td_search_s > 0:
        bg_pre = _gyro_bias(imu, tk, R_c0_b, bg0)
        R_rel = [R_c0_b[i].T @ R_c0_b[i + 1] for i in range(len(tk) - 1)]
        td_shift, td_sigma = td_scan(imu, tk, R_rel, bg_pre, td_search_s)
        if td_shift != 0.0:
            tk = tk + int(round(td_shift * 1e9))
    bg = _gyro_bias(imu, tk, R_c0_b, bg0)
    Cq = sfm.centre_covariance(posed[1:])
    if Cq is None:
        Cq = np.eye(3 * (n - 1)) * (max(rms_px, CENTRE_RMS_FLOOR_PX) / focal_px * depth) ** 2
    al = _align(imu, tk, R_c0_b, pbar_c, Cq, params, bg, p_bc, g_norm, ba_prior_sigma,
                max_g_norm_error)
    s, s_sigma, g_c0, q, v_b = al["s"], al["s_sigma"], al["g_c0"], al["q"], al["v_b"]
    # the linear alignment takes the SfM rotations as exact and cannot use the gyro beyond
    # them: its sigma is pessimistic (measured 30-60 % where the refined scale is within
    # 10 %). With the refinement, the gate is on the refinement's own posterior (below).
    if not refine and s_sigma / s > max_scale_rel_sigma:
        raise _Refuse(f"poor conditioning: scale {s:.3g} +- {s_sigma:.2g} "
                      f"(relative sigma {s_sigma / s:.2f} > {max_scale_rel_sigma}); "
                      f"too little acceleration")
    pims = al["pims"]
    g_free_norm = al["g_free_norm"]

    # --- 7. into the gravity-aligned world frame, yaw of body 0 = 0, body 0 at the origin
    R_w_c0 = _rot_aligning(g_c0, np.array([0.0, 0.0, -1.0]))
    R_w_c0 = _rotz(-_yaw(R_w_c0 @ R_c0_b[0])) @ R_w_c0
    p_c0_b = [s * q[k] - R_c0_b[k] @ p_bc for k in range(n)]
    origin = p_c0_b[0]
    R_wb = [R_w_c0 @ R_c0_b[k] for k in range(n)]
    p_wb = [R_w_c0 @ (p_c0_b[k] - origin) for k in range(n)]
    v_w = [R_w_c0 @ R_c0_b[k] @ v_b[k] for k in range(n)]
    landmarks = {tid: R_w_c0 @ (s * X_ - origin) for tid, X_ in sfm.points.items()}
    result = MotionInitResult(
        success=True, reason="ok", frame_indices=np.asarray(posed, np.int64),
        frame_t_ns=np.asarray(tk, np.int64), R_wb=R_wb, p_wb=p_wb, v_w=v_w, scale=s,
        scale_sigma=s_sigma, bg=bg, ba=np.zeros(3), g_w=np.array([0.0, 0.0, -g_norm]),
        landmarks=landmarks, g_norm_unconstrained=g_free_norm, reprojection_rms_px=rms_px,
        ref_pair=(0, j), parallax_px=par_px, linear_scale=s, td_shift_s=td_shift,
        td_shift_sigma_s=td_sigma)
    if refine:
        _vi_refine(result, sfm, pims, T_BS, focal_px, bg0, ba_prior_sigma, bg_prior_sigma,
                   g_norm, max_scale_rel_sigma)
        rel = result.scale_sigma / result.scale
        if np.isfinite(rel) and rel < DEGENERATE_REL_SIGMA:
            # with noisy sensors a scale known to 0.1 % in seconds is not information but a
            # numerically singular posterior (constant velocity: scale unobservable)
            raise _Refuse(f"poor conditioning: the refinement's scale sigma is degenerate "
                          f"({rel:.1e}); constant velocity? too little acceleration")
        if not result.refined or not np.isfinite(rel) or rel > max_scale_rel_sigma:
            how = "visual-inertial refinement" if result.refined else "linear alignment"
            raise _Refuse(f"poor conditioning: scale {result.scale:.3g} +- "
                          f"{result.scale_sigma:.2g} from the {how} (relative sigma {rel:.2f} "
                          f"> {max_scale_rel_sigma}); too little acceleration")
    return result


def _gyro_bias(imu, tk, R_c0_b, bg0, iterations=3):
    """Gyro bias from the visual body rotations: Gauss-Newton on the residuals
    Log(deltaRij(bg)^T R_bi^T R_bj) over consecutive frames, with the Jacobian by finite
    differences of the re-integration (GTSAM's Python wrapper does not expose the
    preintegration's bias Jacobians; the one-pass _GyroOrientation makes each re-integration
    one loop over the window's samples)."""
    tk = np.asarray(tk, np.int64)
    R_c0_b = np.asarray(R_c0_b, float)
    R_vis = np.einsum("nji,njk->nik", R_c0_b[:-1], R_c0_b[1:])       # R_bi^T R_bj

    def residuals(bg):
        return _rotation_residuals(_GyroOrientation(imu, int(tk[0]), int(tk[-1]), bg).at(tk), R_vis)

    bg = np.asarray(bg0, float).copy()
    h = 1e-4
    for _ in range(iterations):
        r = residuals(bg)
        J = np.stack([(residuals(bg + h * np.eye(3)[a]) - r) / h for a in range(3)], axis=1)
        delta = np.linalg.lstsq(J, -r, rcond=None)[0]
        bg = bg + delta
        if np.linalg.norm(delta) < 1e-7:
            break
    return bg


class _GyroOrientation:
    """The gyro's orientation R(t) (relative to t0) over [t0_ns, t1_ns], bias bg removed,
    integrated once so that the rotation between ANY two instants inside is two lookups.
    The samples are read as the piecewise-linear signal preintegrate() uses (each step with
    the mean of its end values): between two instants this gives preintegrate's deltaRij to
    second order in the sample step. Written here because the td scan needs the same
    rotation for ~50 shifts x every interval, and a GTSAM preintegration per (shift,
    interval) cost ~0.6 s per initialisation attempt."""

    def __init__(self, imu, t0_ns: int, t1_ns: int, bg):
        t = imu.t_ns
        self.t0 = max(int(t0_ns), int(t[0]))
        self.t1 = min(int(t1_ns), int(t[-1]))
        lo = max(int(np.searchsorted(t, self.t0, "right")) - 1, 0)
        hi = min(int(np.searchsorted(t, self.t1, "left")) + 1, len(t))
        self.ts = t[lo:hi].astype(np.int64)
        self.w = imu.gyro[lo:hi] - np.asarray(bg, float)[None]
        dt = np.diff(self.ts) * 1e-9
        steps = Rotation.from_rotvec(0.5 * (self.w[1:] + self.w[:-1]) * dt[:, None]).as_matrix()
        R = np.empty((len(self.ts), 3, 3))
        R[0] = np.eye(3)
        for k in range(len(steps)):          # a cumulative product has no vectorised form
            R[k + 1] = R[k] @ steps[k]
        self.R = R

    def at(self, tq_ns: np.ndarray) -> np.ndarray:
        tq = np.asarray(tq_ns, np.int64)
        j = np.clip(np.searchsorted(self.ts, tq, "right") - 1, 0, len(self.ts) - 2)
        span = (self.ts[j + 1] - self.ts[j]).astype(float)
        h = (tq - self.ts[j]) * 1e-9
        a = np.where(span > 0, (tq - self.ts[j]) / np.maximum(span, 1.0), 0.0)[:, None]
        w_end = (1.0 - a) * self.w[j] + a * self.w[j + 1]
        part = Rotation.from_rotvec(0.5 * (self.w[j] + w_end) * h[:, None]).as_matrix()
        return np.einsum("nij,njk->nik", self.R[j], part)


def _rotation_residuals(Rk: np.ndarray, R_vis: np.ndarray) -> np.ndarray:
    """Log(dR_k^T R_vis_k) for consecutive gyro orientations Rk (n,3,3) (dR_k = R_k^T R_k+1)
    against the visual relative rotations R_vis (n-1,3,3), stacked (3(n-1),)."""
    dR = np.einsum("nji,njk->nik", Rk[:-1], Rk[1:])
    return Rotation.from_matrix(np.einsum("nji,njk->nik", dR, R_vis)).as_rotvec().ravel()


def td_scan(imu, tk, R_rel, bg, half_range_s, step_s=0.0025, min_ratio=9.0):
    """Time offset of the frame instants tk (ns) against the IMU from rotations alone.
    R_rel[i] is the visual body rotation from frame i to frame i+1 (R_bi_bi+1). For each
    candidate shift d in [-half_range_s, half_range_s] the gyro is preintegrated over
    [t_k + d, t_k+1 + d] and compared with the visual relative rotation of the two frames;
    a common gyro-bias correction is fitted linearly per candidate (dR(bg + b) ~ dR Exp(-b dt)).
    The minimum of the residual, refined by a parabola, is the shift when the evidence for
    it is strong (see below). Returns (0, sigma) when there is no interior minimum or the
    evidence is weak (weak rotational excitation: td then stays where it was and the
    estimator finds it)."""
    n = len(tk)
    R_vis = np.asarray(R_rel, float)
    dts = np.diff(tk) * 1e-9
    A = np.vstack([dt * np.eye(3) for dt in dts])
    reach = int(round((max(half_range_s, 2 * step_s) + TD_SCAN_MARGIN_S) * 1e9))
    orient = _GyroOrientation(imu, int(tk[0]) - reach, int(tk[-1]) + reach, bg)

    def cost(d):
        sh = int(round(d * 1e9))
        if tk[0] + sh < orient.t0 or tk[-1] + sh > orient.t1:
            return np.inf
        r = _rotation_residuals(orient.at(np.asarray(tk, np.int64) + sh), R_vis)
        b = np.linalg.lstsq(A, r, rcond=None)[0]
        e = r - A @ b
        return float(e @ e)

    # coarse to fine beyond +-100 ms (large offsets, up to +-250 ms from a buffered camera):
    # a 10 ms grid first, then the fine grid within +-15 ms of its minimum (and of 0). On a
    # 1.5 s keyframe window of a 2 m/s figure-8 its bowl is broad (the fitted gyro bias
    # absorbs the mean rate offset of a shift): -137 / -200 ms found for a true -150 ms. That
    # is close enough for the estimator to converge (a true -250 ms from a 2 m/s motion start:
    # -237 ms found, td -249.4 ms at the end, ATE 84 mm, where +-60 ms left td to false clock
    # steps and ATE 36 m). But the wide search takes spurious minima on weak rotation
    # (1.2 m/s figure-8: -121 / +74 ms for a true -12 ms, both past the 3 sigma ratio: the
    # best of 50 candidates), so vio run searches +-60 ms (init.td_search_ms) by default.
    centre = 0.0
    if half_range_s > TD_COARSE_ABOVE_S + 1e-9:
        coarse = np.arange(-half_range_s, half_range_s + 1e-12, TD_COARSE_STEP_S)
        cc = np.array([cost(d) for d in coarse])
        if np.any(np.isfinite(cc)):
            centre = float(coarse[int(np.argmin(cc))])
        half = TD_FINE_HALF_S
    else:
        half = half_range_s
    grid = np.unique(np.round(np.r_[np.arange(centre - half, centre + half + 1e-12, step_s),
                                    np.arange(-2 * step_s, 2 * step_s + 1e-12, step_s)], 6))
    costs = np.array([cost(d) for d in grid])
    ok = np.isfinite(costs)
    if ok.sum() < TD_SCAN_MIN_POINTS:
        return 0.0, float("nan")
    k = int(np.argmin(costs))
    if k == 0 or k == len(grid) - 1 or not np.all(np.isfinite(costs[k - 1:k + 2])):
        return 0.0, float("nan")
    d = float(grid[k])
    c0, c1, c2 = costs[k - 1:k + 2]
    den = c0 - 2 * c1 + c2
    adjacent = abs(grid[k + 1] - grid[k - 1] - 2 * step_s) < 1e-6
    if den > 0 and adjacent:
        d += 0.5 * (c0 - c2) / den * step_s
    # The cost curve is not a parabola (flat far out, often a narrow noisy dip), so its
    # local curvature is no sigma. The evidence is the likelihood ratio against no shift: the
    # chi2 drop over the residual variance. The shift is taken only above 9 (3 sigma): a
    # shallow minimum can be spurious (measured: +40 ms on a 1 m/s slalom, true -12 ms).
    # Its sigma is the one a parabola through both points would have: |d| / sqrt(ratio).
    k0 = int(np.argmin(np.abs(grid)))
    var = costs[k] / max(3 * (n - 1) - 4, 1)
    if not np.isfinite(costs[k0]):
        return 0.0, float("nan")
    ratio = max((costs[k0] - costs[k]) / var, 1e-12)
    sigma = abs(d) / np.sqrt(ratio)
    log.debug("td scan: %.2f ms, likelihood ratio %.1f (sigma %.2f ms)", d * 1e3, ratio, sigma * 1e3)
    if ratio < min_ratio:
        return 0.0, float("nan")
    return d, float(sigma)


def _solve_ls(A, b, want_cov: bool = True):
    """Dense least squares by the normal equations on unit-norm columns (the system is small;
    an SVD lstsq is ~10x slower here). Returns x, the covariance inflated by the residual
    chi2 per degree of freedom (when > 1), and the plain (A^T A)^-1. A numerically singular
    system is a refusal, not a guess."""
    cn = np.linalg.norm(A, axis=0)
    cn[cn == 0] = 1.0
    An = A / cn
    try:
        cf = scipy.linalg.cho_factor(An.T @ An)
    except np.linalg.LinAlgError:
        raise _Refuse("poor conditioning: the alignment system is singular") from None
    x = scipy.linalg.cho_solve(cf, An.T @ b) / cn
    if not want_cov:
        return x, None, None
    r = A @ x - b
    chi2 = float(r @ r) / max(A.shape[0] - A.shape[1], 1)
    cov0 = scipy.linalg.cho_solve(cf, np.eye(len(cn))) / np.outer(cn, cn)
    return x, cov0 * max(1.0, chi2), cov0


def _align(imu, tk, R_c0_b, pbar_c, Cq, params, bg, p_bc, g_norm, ba_sigma,
           max_g_norm_error) -> dict:
    """Linear visual-inertial alignment: scale, gravity in c0 and body velocities.

    VINS-Mono's LinearAlignment (unknowns v_k, g_c0, s) puts the SfM positions, the noisiest
    input, into the regressor of s, which biases s towards zero (errors-in-variables
    attenuation: 0.5 px of noise over 50 ms frame intervals gave a scale 90x too small in
    the tests). The same model is solved here with the positions as unknowns and the SfM
    positions as measurements, divided through by s so that it stays linear:
      lam = 1/s, q_k = camera centre in c0 (SfM units), u_k = lam * v_k (body frame k),
      gam = lam * g_c0 (gravity acceleration in c0). With R_k = R_c0_bk,
      R_kk1 = R_k^T R_k+1 and the body position p_bk = s q_k - R_k p_bc:
      R_k^T (q_k+1 - q_k) - dt u_k - dt^2/2 R_k^T gam - lam (dP_k + R_kk1 p_bc - p_bc) = 0
      -u_k + R_kk1 u_k+1 - dt R_k^T gam - lam dV_k                                     = 0
      q_k = qbar_k (SfM), whitened by Cq (joint covariance of the centres 1..n-1)
    IMU rows are whitened by GTSAM's preintegrated covariance times lam (they were scaled);
    lam enters those weights, so the free solve is iterated from lam = 1. Then gravity is
    refined on the sphere |g| = g_norm (gam = lam g_norm ghat + B w, B a tangent basis at
    ghat, 4 re-linearisations). Unknowns [q_1..q_n-1, u_0..u_n-1, gam, lam]; q_0 = 0 (gauge).
    The scale sigma adds the effect of an accel bias of ba_sigma per axis (the model sets
    it to zero). Raises _Refuse on a non-positive scale or a free |g| off by more than
    max_g_norm_error."""
    n = len(tk)
    pims = [preintegrate(imu, int(tk[i]), int(tk[i + 1]), params, bg) for i in range(n - 1)]
    nq = 3 * (n - 1)
    iu, ig, il = nq, nq + 3 * n, nq + 3 * n + 3
    nx = il + 1
    Cq = Cq + np.eye(nq) * (1e-6 * np.trace(Cq) / nq + 1e-18)
    Wq = np.linalg.cholesky(np.linalg.inv(Cq)).T
    A_vis = np.zeros((nq, nx))
    A_vis[:, :nq] = Wq
    b_all = np.concatenate([Wq @ np.concatenate(pbar_c[1:]), np.zeros(6 * (n - 1))])
    A_imu, M_ba = [], []
    for k in range(n - 1):
        dt = pims[k].deltaTij()
        Rk, Rk1 = R_c0_b[k], R_c0_b[k + 1]
        Rkk1 = Rk.T @ Rk1
        A = np.zeros((6, nx))
        A[0:3, 3 * k:3 * k + 3] = Rk.T                  # q_{k+1} (column block k)
        if k > 0:
            A[0:3, 3 * (k - 1):3 * k] = -Rk.T           # q_k
        A[0:3, iu + 3 * k:iu + 3 * k + 3] = -dt * np.eye(3)
        A[0:3, ig:ig + 3] = -0.5 * dt * dt * Rk.T
        A[0:3, il] = -(pims[k].deltaPij() + Rkk1 @ p_bc - p_bc)
        A[3:6, iu + 3 * k:iu + 3 * k + 3] = -np.eye(3)
        A[3:6, iu + 3 * k + 3:iu + 3 * k + 6] = Rkk1
        A[3:6, ig:ig + 3] = -dt * Rk.T
        A[3:6, il] = -pims[k].deltaVij()
        C = pims[k].preintMeasCov()[3:9, 3:9] + np.eye(6) * 1e-14    # (dP, dV) block
        Wk = np.linalg.cholesky(np.linalg.inv(C)).T
        A_imu.append(Wk @ A)
        # sensitivity of (dP, dV) to the accel bias (finite differences, see _gyro_bias)
        Jba = np.zeros((6, 3))
        for a in range(3):
            pp = preintegrate(imu, int(tk[k]), int(tk[k + 1]), params, bg, 0.01 * np.eye(3)[a])
            Jba[:, a] = np.r_[pp.deltaPij() - pims[k].deltaPij(),
                              pp.deltaVij() - pims[k].deltaVij()] / 0.01
        M_ba.append(Wk @ Jba)

    def system(lam):
        return np.vstack([A_vis] + [A / lam for A in A_imu]), b_all

    lam = 1.0
    free_ok = True
    for _ in range(3):
        x, _, _ = _solve_ls(*system(lam), want_cov=False)
        if not np.isfinite(x[il]) or x[il] <= 0:
            free_ok = False
            break
        lam = float(x[il])
    g_free_norm = float(np.linalg.norm(x[ig:ig + 3] / lam)) if free_ok else float("nan")
    if not free_ok or not np.isfinite(g_free_norm) or abs(g_free_norm - g_norm) > max_g_norm_error:
        # The free solve ignores |g| = g_norm, the strongest constraint there is; with weak
        # acceleration its optimum can sit at a negative or absurd scale. Scan the scale
        # instead (the problem is linear for a fixed one) with |g| as a soft constraint.
        lam, ghat = _scale_scan(system, il, ig, g_norm)
        if lam is None:
            raise _Refuse("poor conditioning: no scale explains the IMU and the structure "
                          "(free alignment and scale scan both failed)")
    else:
        ghat = x[ig:ig + 3] / np.linalg.norm(x[ig:ig + 3])
    fixed_lam = False
    lam_start, ghat_start = lam, ghat
    it = 0
    while it < 4:
        it += 1
        tmp = np.array([1.0, 0.0, 0.0]) if abs(ghat[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        b1 = np.cross(ghat, tmp)
        b1 /= np.linalg.norm(b1)
        B = np.stack([b1, np.cross(ghat, b1)], axis=1)
        A, b = system(lam)
        Ag = A[:, ig:ig + 3]
        col = (A[:, il] + Ag @ (g_norm * ghat))[:, None]
        if fixed_lam:
            # scale held at the scan's value; gravity direction and the rest solved for
            A2 = np.hstack([A[:, :ig], Ag @ B])
            y, cov, cov0 = _solve_ls(A2, b - col[:, 0] * lam)
            A2 = np.hstack([A2, col])
            cov = scipy.linalg.block_diag(cov, np.zeros((1, 1)))
            cov0 = scipy.linalg.block_diag(cov0, np.zeros((1, 1)))
            y = np.r_[y, lam]
        else:
            A2 = np.hstack([A[:, :ig], Ag @ B, col])
            y, cov, cov0 = _solve_ls(A2, b)
        lam_new = float(y[-1])
        if not np.isfinite(lam_new) or lam_new <= 0:
            # the linearised sphere step left the positive scales: restart from a scan
            # with the scale held (the refinement that follows frees it again)
            if fixed_lam:
                raise _Refuse(f"poor conditioning: refined scale 1/{lam_new:.3g} <= 0")
            lam, ghat = _scale_scan(system, il, ig, g_norm)
            if lam is None:
                raise _Refuse(f"poor conditioning: refined scale 1/{lam_new:.3g} <= 0")
            fixed_lam, it = True, 0
            continue
        lam = lam_new
        gam = lam * g_norm * ghat + B @ y[ig:ig + 2]
        ghat = gam / np.linalg.norm(gam)
    S_ba = cov0 @ A2.T @ np.vstack([np.zeros((nq, 3))] + M_ba)
    var_s = cov[-1, -1] + ba_sigma ** 2 * float(S_ba[-1] @ S_ba[-1])
    return dict(s=1.0 / lam, s_sigma=float(np.sqrt(var_s)) / lam ** 2, g_c0=g_norm * ghat,
                q=[np.zeros(3)] + list(y[:nq].reshape(n - 1, 3)),
                v_b=y[iu:ig].reshape(n, 3) / lam, g_free_norm=g_free_norm, pims=pims)


def _scale_scan(system, il, ig, g_norm, g_sigma=0.3, n=61):
    """Grid search of lam = 1/scale over four decades around 1 (SfM units: |t_ref| = 1):
    for each lam the alignment is a linear least squares in the other unknowns; its cost plus
    ((|g| - g_norm) / g_sigma)^2 picks the best lam (refined by a parabola in log lam).
    Returns (lam, gravity direction in c0) or (None, None)."""
    grid = np.logspace(-2, 2, n)
    costs, dirs = [], []
    for lam in grid:
        A, b = system(lam)
        keep = np.ones(A.shape[1], bool)
        keep[il] = False
        try:
            x, _, _ = _solve_ls(A[:, keep], b - A[:, il] * lam, want_cov=False)
        except _Refuse:
            costs.append(np.inf)
            dirs.append(None)
            continue
        r = A[:, keep] @ x - (b - A[:, il] * lam)
        gam = x[ig:ig + 3]
        gn = float(np.linalg.norm(gam)) / lam
        costs.append(float(r @ r) + ((gn - g_norm) / g_sigma) ** 2)
        dirs.append(gam / max(np.linalg.norm(gam), 1e-300))
    costs = np.asarray(costs)
    if not np.any(np.isfinite(costs)):
        return None, None
    k = int(np.argmin(costs))
    lam = float(grid[k])
    if 0 < k < n - 1 and np.all(np.isfinite(costs[k - 1:k + 2])):
        c0, c1, c2 = costs[k - 1:k + 2]
        den = c0 - 2 * c1 + c2
        if den > 0:
            step = np.log(grid[1] / grid[0])
            lam = float(np.exp(np.log(grid[k]) + 0.5 * (c0 - c2) / den * step))
    return lam, dirs[k]


def _vi_refine(res: MotionInitResult, sfm: _SfM, pims: list, T_BS: np.ndarray,
               focal_px: float, bg0: np.ndarray, ba_prior_sigma: float, bg_prior_sigma: float,
               g_norm: float, max_rel_sigma: float | None = None) -> None:
    """Visual-inertial bundle adjustment of the aligned initial state, in place: body poses,
    velocities, one IMU bias for the window and the landmarks, with GTSAM ImuFactors between
    the frames and reprojection factors through T_BS (GenericProjectionFactorCal3_S2 with a
    body_P_sensor). The up-to-scale SfM cannot separate a slow rotation drift from a change
    of translation (the bas-relief ambiguity of a narrow field of view), and the linear
    alignment takes its rotations as exact; here the gyro and the gravity direction seen by
    the accelerometer constrain that drift. Gauge: the first body's position and world yaw
    are held by a prior (roll and pitch are observable through gravity and stay free). Keeps
    the linear result (res.refined False) when the optimisation fails."""
    posed = list(res.frame_indices)
    n = len(posed)
    K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
    body_P_cam = gtsam.Pose3(T_BS)
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(1.345),
        gtsam.noiseModel.Isotropic.Sigma(2, 1.0 / focal_px))
    graph = gtsam.NonlinearFactorGraph()
    vals = gtsam.Values()
    for i, k in enumerate(posed):
        vals.insert(X(i), gtsam.Pose3(gtsam.Rot3(res.R_wb[i]), res.p_wb[i]))
        vals.insert(V(i), np.asarray(res.v_w[i], float))
        ids, xy = sfm.obs[k]
        for a, tid in enumerate(ids.tolist()):
            if tid in res.landmarks and (k, tid) not in sfm.excluded:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(
                    gtsam.Point2(*xy[a]), noise, X(i), L(tid), K, False, False, body_P_cam))
    for tid, p in res.landmarks.items():
        vals.insert(L(tid), gtsam.Point3(*p))
    vals.insert(B(0), gtsam.imuBias.ConstantBias(np.zeros(3), np.asarray(res.bg, float)))
    for i in range(n - 1):
        graph.add(gtsam.ImuFactor(X(i), V(i), X(i + 1), V(i + 1), B(0), pims[i]))
    graph.add(gtsam.PriorFactorConstantBias(
        B(0), gtsam.imuBias.ConstantBias(np.zeros(3), np.asarray(bg0, float)),
        gtsam.noiseModel.Diagonal.Sigmas(np.r_[[ba_prior_sigma] * 3, [bg_prior_sigma] * 3])))
    # gauge prior on body 0: position (1 mm) and yaw about world z (1e-4 rad); Pose3's
    # tangent is [body rotation, body translation], world z in body axes is R^T e_z
    a = res.R_wb[0].T @ np.array([0.0, 0.0, 1.0])
    info = np.zeros((6, 6))
    info[:3, :3] = np.outer(a, a) / 1e-4 ** 2 + np.eye(3) / 10.0 ** 2
    info[3:, 3:] = np.eye(3) / 1e-3 ** 2
    graph.add(gtsam.PriorFactorPose3(X(0), vals.atPose3(X(0)),
                                     gtsam.noiseModel.Gaussian.Information(info)))
    if max_rel_sigma is not None:
        rel0 = _scale_rel_sigma(graph, vals, n - 1, T_BS)
        if rel0 is not None and rel0 > PRECHECK_REFINE_FACTOR * max_rel_sigma:
            raise _Refuse(f"poor conditioning (before the visual-inertial refinement): scale "
                          f"relative sigma {rel0:.2f} > {PRECHECK_REFINE_FACTOR:g} x "
                          f"{max_rel_sigma}; too little acceleration")
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-6)
    try:
        e0 = graph.error(vals)
        out = gtsam.LevenbergMarquardtOptimizer(graph, vals, params).optimize()
        e1 = graph.error(out)
    except RuntimeError as err:
        log.info("visual-inertial refinement failed (%s); keeping the linear alignment", err)
        return
    if not np.isfinite(e1) or e1 > e0:
        return
    # a refinement that moves the scale far beyond the alignment's own uncertainty has found
    # another minimum; keep the linear result then
    c0 = out.atPose3(X(0)).transformFrom(T_BS[:3, 3])
    j = posed.index(res.ref_pair[1])
    scale_new = float(np.linalg.norm(out.atPose3(X(j)).transformFrom(T_BS[:3, 3]) - c0))
    if abs(scale_new / res.linear_scale - 1.0) > max(0.3, 5.0 * res.scale_sigma / res.scale):
        log.info("visual-inertial refinement moved the scale %.3g -> %.3g; keeping the "
                 "linear alignment", res.linear_scale, scale_new)
        return
    R_wb = [out.atPose3(X(i)).rotation().matrix() for i in range(n)]
    p_wb = [np.asarray(out.atPose3(X(i)).translation()) for i in range(n)]
    v_w = [np.asarray(out.atVector(V(i))) for i in range(n)]
    bias = out.atConstantBias(B(0))
    # restore the gauge exactly (the prior holds it only to its sigmas)
    Rz = _rotz(-_yaw(R_wb[0]))
    o = p_wb[0].copy()
    res.R_wb = [Rz @ R for R in R_wb]
    res.p_wb = [Rz @ (p - o) for p in p_wb]
    res.v_w = [Rz @ v for v in v_w]
    res.landmarks = {tid: Rz @ (np.asarray(out.atPoint3(L(tid))) - o) for tid in res.landmarks}
    res.bg = np.asarray(bias.gyroscope())
    res.ba = np.asarray(bias.accelerometer())
    # scale: metres per SfM unit = metric distance of the reference pair's camera centres
    j = posed.index(res.ref_pair[1])
    c = [p + R @ T_BS[:3, 3] for R, p in zip(res.R_wb, res.p_wb)]
    res.scale = float(np.linalg.norm(c[j] - c[0]))
    # the refinement's own scale sigma: the posterior sigma of the newest camera centre along
    # the baseline from the first (whose position the gauge prior pins), over that baseline
    res.scale_sigma = res.scale_sigma * res.scale / res.linear_scale
    d = c[n - 1] - c[0]
    sig = _centre_sigma_along(graph, out, n - 1, T_BS, d)
    if sig is None:
        log.info("no marginal covariance from the refinement; keeping the alignment's scale sigma")
    else:
        res.scale_sigma = res.scale * sig / float(np.linalg.norm(d))
    res.refined = True


def _scale_rel_sigma(graph, vals, last: int, T_BS: np.ndarray):
    """The scale's relative sigma in the refinement's graph linearised at vals (its start:
    the pre-check), as _vi_refine takes it after optimising; None without marginals."""
    P0, Pl = vals.atPose3(X(0)), vals.atPose3(X(last))
    d = (Pl.rotation().matrix() @ T_BS[:3, 3] + np.asarray(Pl.translation())
         - P0.rotation().matrix() @ T_BS[:3, 3] - np.asarray(P0.translation()))
    sig = _centre_sigma_along(graph, vals, last, T_BS, d)
    return None if sig is None else sig / float(np.linalg.norm(d))


def _centre_sigma_along(graph, vals, last: int, T_BS: np.ndarray, d: np.ndarray):
    """The posterior sigma, in graph linearised at vals, of body `last`'s camera centre along
    d (the baseline from the first camera, whose position the gauge prior pins); None when the
    marginals cannot be had."""
    try:
        cov = gtsam.Marginals(graph, vals).marginalCovariance(X(last))
    except (RuntimeError, ValueError, np.linalg.LinAlgError):
        return None
    Rl = vals.atPose3(X(last)).rotation().matrix()
    # Pose3 tangent [rot, trans] in the body frame; the camera centre moves with both
    J = np.hstack([-Rl @ _skew(T_BS[:3, 3]), Rl])
    u = d / np.linalg.norm(d)
    return float(np.sqrt(u @ J @ cov @ J.T @ u))
