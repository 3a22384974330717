"""The sliding-window visual-inertial estimator with the camera-IMU time offset as a state.

What it does
- Keyframe states X(i) (gtsam.Pose3, body in world), V(i) (velocity), B(i) (IMU bias), one
  per camera frame, linked by GTSAM CombinedImuFactors whose intervals are cut at the
  keyframe instants t_cam + s(theta); when td moves by more than `recut_threshold_ms` the
  intervals are re-cut (VINS-Mono's coarse-to-fine compensation) and the states shifted
  along their own motion, so tens of milliseconds are handled, not only small shifts.
- T(0): the time parameters theta = [td, (k_exposure), (clock drift rate), (line time)],
  shared by the window, with a random walk applied between frames (drift tracking).
  C(0): the camera extrinsic T_bc when the `extrinsics` model is on.
- Landmarks are explicit world points, one variable per track *chunk*: a chunk collects a
  track's observations while its first keyframe is in the window and is marginalised with
  that keyframe; the track then continues as a new chunk initialised at the old estimate.
  Every observation enters the estimator exactly once (no double counting) and each
  observation keeps its own td shift (Qin & Shen 2018), which anchored inverse depth would
  not (its anchor observation is treated as exact).

Why our own window instead of gtsam.*FixedLagSmoother
- Per-observation Python factors cost ~45 us each to linearise (measured with gtsam 4.3.0),
  which caps a 1,500-observation window near 0.3x real time. Here the reprojection
  Jacobians are computed for all observations at once in numpy and the landmarks are
  eliminated by a block-diagonal Schur complement before a dense solve of the ~150-dim
  keyframe system. GTSAM provides the IMU preintegration, its factors (linearised in C++),
  priors, zero-velocity factors and all manifold retractions.
- The td gate needs the information the window alone has on td (its marginal sigma, which
  sees the correlation with the poses), a by-product of the same dense system.
- Marginalisation is the exact Schur complement of the linearised factors touching the
  oldest keyframe; the result is kept as a dense Gaussian prior with first-estimate
  Jacobians (nothing is thrown away).

This module does no file I/O and no argument parsing (see vio.pipeline).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
import scipy.linalg
from gtsam.symbol_shorthand import B, C, T, V, X

from vio.factors.imu import ImuBuffer, make_params
from vio.factors.reprojection import reprojection

THETA_NAMES = ("td", "exposure", "clock_drift", "rolling_shutter")

# The gauge of the first keyframe: position and yaw are unobservable in VIO, so they are fixed
# (1e-4: tight, not a hard constraint that would make the system singular in a solver that
# needs a positive-definite Hessian); roll and pitch come from gravity, known to ~0.6 deg at a
# static start (0.1 m/s^2 accelerometer bias / g) and ~1.1 deg from a motion alignment.
GAUGE_SIGMA_POS_YAW = 1e-4          # [m], [rad]
GAUGE_SIGMA_ROLL_PITCH_STATIC = 0.01   # [rad]
GAUGE_SIGMA_ROLL_PITCH_MOTION = 0.02   # [rad]
# Levenberg-Marquardt damping kept within [LM_LAMBDA_MIN, LM_LAMBDA_MAX] between frames: the
# next frame starts from the last damping (few iterations a frame), but never so high that a
# frame's first step is a crawl, nor so low that the dense solve loses its ridge.
LM_LAMBDA_MIN = 1e-8
LM_LAMBDA_MAX = 1e-2


@dataclass
class Keyframe:
    id: int
    t_cam: float            # camera stamp, seconds from the sequence reference (camera clock)
    coeff: np.ndarray       # frame-level coefficients of theta (row term excluded)
    s_lin: float            # time shift used to cut this keyframe's instant
    track_ids: np.ndarray
    xy: np.ndarray          # (n,2) undistorted normalised coordinates
    vel: np.ndarray         # (n,2) image velocity [1/s] in normalised coordinates
    row_c: np.ndarray       # (n,) row - H/2 [px]
    chunk: np.ndarray       # (n,) chunk id per observation (-1: none)
    static: bool = False
    is_keyframe: bool | None = None   # decided when it becomes the second newest

    @property
    def t_state(self) -> float:
        return self.t_cam + self.s_lin


@dataclass
class Prior:
    """Dense Gaussian on `keys` in local coordinates at `lin` (0.5 dx'H dx - g'dx)."""
    keys: list
    dims: list
    H: np.ndarray
    g: np.ndarray
    lin: gtsam.Values


@dataclass
class StepResult:
    t_state: float
    td: float
    sigma: float
    excitation: float
    status: str
    theta: np.ndarray
    theta_sigma: np.ndarray
    pose_cov: np.ndarray | None = None   # (6,6) newest keyframe, [rot, trans], body frame
    vision_rms: float = float("nan")     # whitened (robust) RMS of the window's reprojection
                                         # residuals at the last linearisation (~1 when sane)


@dataclass
class Counters:
    obs_rejected_chi2: int = 0
    obs_rejected_depth: int = 0     # before the solve: the landmark is at or behind the camera plane
    obs_unused_pending: int = 0
    chunks_rejected_depth: int = 0
    chunks_consumed: int = 0
    recuts: int = 0
    frames_dropped_not_keyframe: int = 0
    static_intervals: int = 0
    lm_iterations: int = 0
    clock_steps: int = 0


@dataclass
class StageTimes:
    preintegration: float = 0.0
    linearise_optimise: float = 0.0
    marginalise: float = 0.0
    bookkeeping: float = 0.0

    def as_dict(self):
        return {k: round(v, 4) for k, v in self.__dict__.items()}


def _segment_sum(A: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Sums of A[bounds[i]:bounds[i+1]] along axis 0 (empty segments give zeros)."""
    cs = np.concatenate([np.zeros((1,) + A.shape[1:]), np.cumsum(A, axis=0)])
    return cs[bounds[1:]] - cs[bounds[:-1]]


def _inv3(A: np.ndarray) -> np.ndarray:
    """Batched inverse of symmetric 3x3 matrices by the adjugate (much faster than
    np.linalg.inv on many tiny matrices)."""
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    co00 = d * f - e * e
    co01 = c * e - b * f
    co02 = b * e - c * d
    det = a * co00 + b * co01 + c * co02
    inv = np.empty_like(A)
    inv[:, 0, 0] = co00
    inv[:, 0, 1] = inv[:, 1, 0] = co01
    inv[:, 0, 2] = inv[:, 2, 0] = co02
    inv[:, 1, 1] = a * f - c * c
    inv[:, 1, 2] = inv[:, 2, 1] = b * c - a * e
    inv[:, 2, 2] = a * d - b * b
    return inv / det[:, None, None]


class Estimator:
    def __init__(self, cfg: dict, imu: ImuBuffer, imu_calib, T_bc: np.ndarray, focal: float,
                 theta_models: list[str], estimate_extrinsics: bool, td_init_s: float,
                 td_mode: str, t_drift_ref: float = 0.0):
        self._init_args = (cfg, imu, imu_calib, T_bc, focal, theta_models, estimate_extrinsics,
                           td_init_s, td_mode, t_drift_ref)
        self.cfg = cfg
        self.imu = imu
        self.imu_calib = imu_calib
        self.params = make_params(imu_calib, cfg["imu"]["gravity"], cfg["imu"]["noise_scale"],
                                  cfg["imu"]["integration_sigma"])
        self.gravity = np.array([0.0, 0.0, -cfg["imu"]["gravity"]])
        self.T_bc0 = gtsam.Pose3(np.asarray(T_bc, float))
        self.theta_models = ["td"] + [m for m in theta_models if m != "td"]
        self.n_theta = len(self.theta_models)
        self.ext = bool(estimate_extrinsics)
        self.n_glob = self.n_theta + (6 if self.ext else 0)
        self.td_mode = td_mode
        self.t_drift_ref = t_drift_ref
        vc = cfg["vision"]
        self.sigma_n = vc["pixel_sigma_px"] / focal
        self.residual_scale = 1.0        # the window's robust residual spread (set by _reject_outliers)
        self.huber = vc["huber_px"] / vc["pixel_sigma_px"]
        self.focal = focal
        tdc = cfg["td"]
        self.rw_var_per_s = (tdc["random_walk_ms_per_sqrt_s"] * 1e-3) ** 2
        if "clock_drift" in theta_models:
            # the drift-rate state carries the change of td: a random walk on top would
            # absorb part of a linear drift and bias the rate low (measured ~10 %)
            self.rw_var_per_s *= float(cfg["models"]["clock_drift_rw_factor"])
        self.gate_sigma = tdc["gate_sigma_ms"] * 1e-3
        self.recut = tdc["recut_threshold_ms"] * 1e-3
        self.rate_window_s = float(cfg["imu"]["rate_window_ms"]) * 1e-3
        self.W = int(cfg["window"]["size"])
        self.t_start = None              # first state of this initialisation (window_size)
        self.start_window_s = None       # how long the last start window lasted (summary)
        # (newest frame's t_cam, theta after its solve): a clock step's pre-step frames are
        # frozen at the offset from before the step's first frames entered (_clock_step)
        self._theta_hist: list = []

        self.values = gtsam.Values()
        theta0 = np.zeros(self.n_theta)
        theta0[0] = td_init_s
        self.values.insert(T(0), theta0)
        if self.ext:
            self.values.insert(C(0), self.T_bc0)
        self.window: list[Keyframe] = []
        self.factors: list = []      # (gtsam factor, set of keyframe ids, tag)
        self.prior: Prior | None = None
        self.next_id = 0
        # chunk table
        self._ch_cap = 0
        self.ch_P = np.zeros((0, 3))
        self.ch_state = np.zeros(0, np.int8)   # 0 free slot/dead, 1 pending, 2 active
        self.ch_first = np.zeros(0, np.int64)
        self.ch_track = np.zeros(0, np.int64)
        self.ch_has_init = np.zeros(0, bool)
        self.n_chunks = 0
        self.track_chunk: dict[int, int] = {}
        self.track_point: dict[int, np.ndarray] = {}
        self.track_seed: dict[int, tuple] = {}   # track -> (camera centre, world ray) before the window
        self.counters = Counters()
        self.times = StageTimes()
        self.held = td_mode != "online"
        self.last_good_td = td_init_s
        self.ext_sigma = None     # marginal sigma of the extrinsic ([rot rad, trans m]) when estimated
        self._theta_prior_added = False
        self.finished_poses: list = []   # (t_state, Pose3) of keyframes that left the window
        # dropped (non-key) frames: kept relative to the keyframe before them and written when
        # that keyframe is final, so the trajectory is one consistent estimate, not a mix of
        # 1-frame-old poses (dropped) and window-refined ones (keyframes): a sawtooth of
        # several cm between neighbours when the window corrects a drift
        self._dropped_rel: dict = {}     # keyframe id -> [(t_cam, coeff, Pose3 relative to it)]
        self.lam = cfg["window"]["lm_lambda0"]
        self.residual_log: list = []
        # where the final residuals of observations leaving the window go (rows of 10
        # floats, see _record_residuals): kept in memory unless the caller streams them
        self.residual_sink = self.residual_log.append
        self.park_anchor = None           # pose held while the platform is detected static
        self.steps: list = []             # detected clock steps (see _clock_step)
        self._step_hist: list = []
        self._step_cooldown = 0    # rows: t_cam, track, row-H/2, x, y, vx, vy, rx, ry, depth

    # ------------------------------------------------------------------ chunks
    def _new_chunk(self, track: int, first: int, P=None) -> int:
        if self.n_chunks >= self._ch_cap:
            cap = max(1024, 2 * self._ch_cap)
            for name, dt, shape in (("ch_P", float, (cap, 3)), ("ch_state", np.int8, (cap,)),
                                    ("ch_first", np.int64, (cap,)), ("ch_track", np.int64, (cap,)),
                                    ("ch_has_init", bool, (cap,))):
                old = getattr(self, name)
                new = np.zeros(shape, dt)
                new[: old.shape[0]] = old
                setattr(self, name, new)
            self._ch_cap = cap
        c = self.n_chunks
        self.n_chunks += 1
        self.ch_state[c] = 1
        self.ch_first[c] = first
        self.ch_track[c] = track
        # (a slot can be a reused one after _compact_chunks: everything is set here)
        self.ch_P[c] = 0.0 if P is None else P
        self.ch_has_init[c] = P is not None
        return c

    # ------------------------------------------------------------------ keys / layout
    def theta(self) -> np.ndarray:
        return np.asarray(self.values.atVector(T(0)), float)

    def T_bc(self) -> gtsam.Pose3:
        return self.values.atPose3(C(0)) if self.ext else self.T_bc0

    def frame_coeff(self, t_cam: float, exposure_s: float) -> np.ndarray:
        c = np.zeros(self.n_theta)
        for k, m in enumerate(self.theta_models):
            if m == "td":
                c[k] = 1.0
            elif m == "exposure":
                c[k] = exposure_s
            elif m == "clock_drift":
                c[k] = t_cam - self.t_drift_ref
            # rolling_shutter: per observation (row term), zero at frame level
        return c

    def _layout(self):
        off = {}
        for w, kf in enumerate(self.window):
            off[X(kf.id)] = (15 * w, 6)
            off[V(kf.id)] = (15 * w + 6, 3)
            off[B(kf.id)] = (15 * w + 9, 6)
        n = 15 * len(self.window)
        off[T(0)] = (n, self.n_theta)
        if self.ext:
            off[C(0)] = (n + self.n_theta, 6)
        return off, n + self.n_glob

    @staticmethod
    def _idx(off, keys):
        return np.concatenate([np.arange(off[k][0], off[k][0] + off[k][1]) for k in keys])

    # ------------------------------------------------------------------ initialisation
    def initialise(self, kf: Keyframe, R_wb: np.ndarray, p_wb: np.ndarray, v_w: np.ndarray,
                   bg: np.ndarray, ba: np.ndarray, moving: bool,
                   velocity_sigma: float | None = None):
        ic = self.cfg["init"]
        # the start window (window_size) after a motion start only: a static start knows
        # its velocity (zero) and so its scale from the first IMU samples
        self.t_start = kf.t_state if moving else None
        self.start_window_s = None
        pose = gtsam.Pose3(gtsam.Rot3(R_wb), np.asarray(p_wb, float))
        bias = gtsam.imuBias.ConstantBias(np.asarray(ba, float), np.asarray(bg, float))
        self._insert_kf(kf, pose, np.asarray(v_w, float), bias)
        # gauge: position and yaw fixed; roll/pitch from gravity (static) or alignment
        rp = GAUGE_SIGMA_ROLL_PITCH_MOTION if moving else GAUGE_SIGMA_ROLL_PITCH_STATIC
        pose_sig = np.r_[rp, rp, [GAUGE_SIGMA_POS_YAW] * 4]
        self._add_factor(gtsam.PriorFactorPose3(X(kf.id), pose, gtsam.noiseModel.Diagonal.Sigmas(pose_sig)), {kf.id}, "init")
        vs = ic["velocity_sigma"] * (10 if moving else 1) if velocity_sigma is None else velocity_sigma
        self._add_factor(gtsam.PriorFactorVector(V(kf.id), np.asarray(v_w, float), gtsam.noiseModel.Isotropic.Sigma(3, vs)), {kf.id}, "init")
        bsig = np.r_[[ic["bias_accel_sigma"]] * 3, [ic["bias_gyro_sigma"]] * 3]
        self._add_factor(gtsam.PriorFactorConstantBias(B(kf.id), bias, gtsam.noiseModel.Diagonal.Sigmas(bsig)), {kf.id}, "init")
        # time parameters prior
        mc = self.cfg["models"]
        sig = []
        for m in self.theta_models:
            sig.append({"td": self.cfg["td"]["prior_sigma_ms"] * 1e-3,
                        "exposure": mc["exposure_prior_sigma"],
                        "clock_drift": mc["clock_drift_prior_sigma_ppm"] * 1e-6,
                        "rolling_shutter": mc["rolling_shutter_prior_sigma_us"] * 1e-6}[m])
        self._add_factor(gtsam.PriorFactorVector(T(0), self.theta(), gtsam.noiseModel.Diagonal.Sigmas(np.array(sig))), set(), "theta_prior")
        if self.ext:
            es = np.r_[[np.deg2rad(mc["extrinsics_prior_sigma_deg"])] * 3, [mc["extrinsics_prior_sigma_cm"] * 0.01] * 3]
            self._add_factor(gtsam.PriorFactorPose3(C(0), self.T_bc0, gtsam.noiseModel.Diagonal.Sigmas(es)), set(), "ext_prior")
        self._attach_observations(kf)

    def restart(self, td_s: float):
        """Forget the window, its prior and its landmarks (the estimate failed, see
        vio.health) and start from td_s, ready for initialise(). What the run has produced
        stays: finished poses, counters, stage times, residual records, clock steps. The
        keyframes still in the window are not written (they are the failed estimate)."""
        keep = {k: getattr(self, k) for k in ("counters", "times", "finished_poses", "residual_log",
                                             "residual_sink", "steps", "next_id")}
        theta = self.theta()
        self.__init__(*self._init_args)
        for k, v in keep.items():
            setattr(self, k, v)
        theta[0] = float(td_s)
        self.values.update(T(0), theta)
        self.last_good_td = float(td_s)

    def set_td(self, td_s: float):
        """Start from another td (before initialise: the initialisation found a better
        starting value than td_init)."""
        theta = self.theta()
        theta[0] = float(td_s)
        self.values.update(T(0), theta)
        self.last_good_td = float(td_s)

    def seed_landmarks(self, points: dict):
        """World points of tracks known before the window (from the initialisation): the
        chunks of the first keyframe start from them instead of waiting for triangulation."""
        for tid, P in points.items():
            self.track_point[int(tid)] = np.asarray(P, float)
        for kf in self.window:
            for c in kf.chunk:
                t = int(self.ch_track[c])
                if c >= 0 and t in self.track_point:
                    self.ch_P[c] = self.track_point[t]
                    self.ch_has_init[c] = True

    def _insert_kf(self, kf, pose, vel, bias):
        self.values.insert(X(kf.id), pose)
        self.values.insert(V(kf.id), vel)
        self.values.insert(B(kf.id), bias)
        self.window.append(kf)

    def _add_factor(self, f, kf_ids: set, tag: str):
        self.factors.append((f, set(kf_ids), tag))

    def make_keyframe(self, t_cam, exposure_s, track_ids, xy, vel, row_c) -> Keyframe:
        coeff = self.frame_coeff(t_cam, exposure_s)
        s = float(coeff @ self.theta())
        kf = Keyframe(self.next_id, t_cam, coeff, s, np.asarray(track_ids, np.int64), np.asarray(xy, float),
                      np.asarray(vel, float), np.asarray(row_c, float), -np.ones(len(track_ids), np.int64))
        self.next_id += 1
        return kf

    # ------------------------------------------------------------------ adding frames
    def _gap_params(self, gap_s: float):
        """Preintegration noise for an interval that overlaps an IMU gap of gap_s seconds:
        the motion there was not measured, only bounded. An unknown acceleration of std A
        (imu.gap_accel_sigma) moves the velocity by ~A gap_s, which a white-noise density
        of A sqrt(gap_s) reproduces over the gap; likewise the rotation rate. The factor then
        still links the states, but the window relies on vision there."""
        ic = self.cfg["imu"]
        nd_a = self.imu_calib.accelerometer_noise_density * ic["noise_scale"]
        nd_g = self.imu_calib.gyroscope_noise_density * ic["noise_scale"]
        ad = max(nd_a, float(ic["gap_accel_sigma"]) * np.sqrt(gap_s))
        gd = max(nd_g, float(ic["gap_gyro_sigma"]) * np.sqrt(gap_s))
        return make_params(self.imu_calib, ic["gravity"], ic["noise_scale"],
                           ic["integration_sigma"], gyro_density=gd, accel_density=ad)

    def _imu_factor(self, a: Keyframe, b: Keyframe):
        bias = self.values.atConstantBias(B(a.id))
        gap = self.imu.gap_within(a.t_state, b.t_state)
        params = self.params if gap <= 0 else self._gap_params(gap)
        pim = self.imu.preintegrate(params, bias, a.t_state, b.t_state)
        return gtsam.CombinedImuFactor(X(a.id), V(a.id), X(b.id), V(b.id), B(a.id), B(b.id), pim), pim

    def add_keyframe(self, kf: Keyframe, static: bool):
        t0 = time.perf_counter()
        prev = self.window[-1]
        f, pim = self._imu_factor(prev, kf)
        state = gtsam.NavState(self.values.atPose3(X(prev.id)), self.values.atVector(V(prev.id)))
        bias = self.values.atConstantBias(B(prev.id))
        pred = pim.predict(state, bias)
        kf.static = static
        self._insert_kf(kf, pred.pose(), pred.velocity(), bias)
        self._add_factor(f, {prev.id, kf.id}, "imu")
        if static:
            sc = self.cfg["static"]
            self.counters.static_intervals += 1
            self._add_factor(gtsam.PriorFactorVector(V(kf.id), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sc["zupt_sigma_m_s"])), {kf.id}, "zupt")
            # A parked platform is anchored to ONE pose, the estimate when the park began:
            # chaining frame-to-frame "no motion" factors still lets the whole window creep
            # (measured: 0.2-0.7 m over a 20 s park after an imperfect drive), an anchor not.
            s = sc["still_pose_sigma_m"]
            if self.park_anchor is None:
                self.park_anchor = self.values.atPose3(X(prev.id))
            self._add_factor(gtsam.PriorFactorPose3(X(kf.id), self.park_anchor, gtsam.noiseModel.Isotropic.Sigma(6, s)), {kf.id}, "still")
        else:
            self.park_anchor = None
        # td random walk between frames, applied to the prior's td entry (covariance form)
        dt = kf.t_cam - prev.t_cam
        if self.prior is not None and self.td_mode == "online" and dt > 0:
            self._inflate_prior_theta(self.rw_var_per_s * dt)
        self.times.preintegration += time.perf_counter() - t0
        t1 = time.perf_counter()
        self._attach_observations(kf)
        self.times.bookkeeping += time.perf_counter() - t1

    # ------------------------------------------------------------------ keyframe selection
    def select_keyframe(self):
        """Keep the second-newest frame as a keyframe only if it moved enough from the last
        keyframe (median feature displacement >= kf_parallax_px), or too long has passed,
        or the tracks thinned out; otherwise drop it (VINS-Mono's second-newest
        marginalisation, here without its visual measurements). At low speed this spreads
        the window over more baseline, which scale and triangulation need."""
        kc = self.cfg["window"]
        if len(self.window) < 3 or float(kc["kf_parallax_px"]) <= 0:
            for kf in self.window[:-1]:
                kf.is_keyframe = True if kf.is_keyframe is None else kf.is_keyframe
            return
        a, b, c = self.window[-3], self.window[-2], self.window[-1]
        if b.is_keyframe is not None:
            return
        common, ia, ib = np.intersect1d(a.track_ids, b.track_ids, return_indices=True)
        par = float(np.median(np.linalg.norm(a.xy[ia] - b.xy[ib], axis=1))) * self.focal if common.size else np.inf
        # parked frames stay: their zero-velocity anchors hold the platform, and the window
        # then leaves the drive behind within size/20 Hz, so a park is `held` promptly
        if (b.static or par >= kc["kf_parallax_px"] or b.t_cam - a.t_cam >= kc["kf_max_interval_s"]
                or common.size < 0.5 * max(1, a.track_ids.size)):
            b.is_keyframe = True
            return
        self._drop(b, a, c)

    def _drop(self, b: Keyframe, a: Keyframe, c: Keyframe):
        self.counters.frames_dropped_not_keyframe += 1
        rel = self.values.atPose3(X(a.id)).between(self.values.atPose3(X(b.id)))
        self._dropped_rel.setdefault(a.id, []).append((b.t_cam, b.coeff, rel))
        self.factors = [(f, k, t) for f, k, t in self.factors if b.id not in k]
        if self.prior is not None and X(b.id) in self.prior.keys:
            self._marginalise_from_prior([X(b.id), V(b.id), B(b.id)])
        for key in (X(b.id), V(b.id), B(b.id)):
            self.values.erase(key)
        self.window.remove(b)
        self._add_factor(self._imu_factor(a, c)[0], {a.id, c.id}, "imu")
        # its observations are dropped; chunks that started there start at c (or end)
        in_c = set(c.track_ids.tolist())
        for j in np.nonzero(b.chunk >= 0)[0]:
            ch = int(b.chunk[j])
            if self.ch_first[ch] == b.id:
                if int(b.track_ids[j]) in in_c:
                    self.ch_first[ch] = c.id
                else:
                    self.ch_state[ch] = 0
        cnt = {}
        for kf in self.window:
            for ch in kf.chunk[kf.chunk >= 0].tolist():
                cnt[ch] = cnt.get(ch, 0) + 1
        for ch in set(b.chunk[b.chunk >= 0].tolist()):
            if self.ch_state[ch] == 2 and cnt.get(ch, 0) < 2:
                self.ch_state[ch] = 1
                self.ch_has_init[ch] = True

    def _marginalise_from_prior(self, drop_keys):
        pr = self.prior
        offs, o = {}, 0
        for k, d in zip(pr.keys, pr.dims):
            offs[k] = (o, d)
            o += d
        m = np.concatenate([np.arange(offs[k][0], offs[k][0] + offs[k][1]) for k in drop_keys])
        keep = np.setdiff1d(np.arange(o), m)
        Hmm = pr.H[np.ix_(m, m)] + 1e-9 * np.eye(m.size)
        Hkm = pr.H[np.ix_(keep, m)]
        S = np.linalg.solve(Hmm, np.column_stack([Hkm.T, pr.g[m]]))
        pr.H = pr.H[np.ix_(keep, keep)] - Hkm @ S[:, :-1]
        pr.H = 0.5 * (pr.H + pr.H.T)
        pr.g = pr.g[keep] - Hkm @ S[:, -1]
        kept = [(k, d) for k, d in zip(pr.keys, pr.dims) if k not in drop_keys]
        pr.keys = [k for k, _ in kept]
        pr.dims = [d for _, d in kept]
        for k in drop_keys:
            pr.lin.erase(k)

    def _freeze_before(self, t_cam_onset: float, th: np.ndarray):
        """Frames of the window stamped before a clock step keep the offset they were taken
        with, th (the time parameters from before the step): their instant t_cam + coeff.th
        is baked into t_cam and they stop depending on the time parameters, so the re-opened
        td is learnt from the frames after the step only (a single td for a window that
        straddles the step is wrong for both sides). A state cut at another shift is moved to
        that instant by the next re-cut (s_lin keeps the difference, its coeff is zero)."""
        for kf in self.window:
            if kf.t_cam < t_cam_onset - 1e-9:
                target = float(kf.coeff @ th)
                kf.t_cam = kf.t_cam + target
                kf.s_lin = kf.s_lin - target     # t_state unchanged until the re-cut
                kf.coeff = np.zeros_like(kf.coeff)
        for lst in self._dropped_rel.values():
            for i, (t_cam, coeff, rel) in enumerate(lst):
                if t_cam < t_cam_onset - 1e-9:
                    lst[i] = (t_cam + float(coeff @ th), np.zeros_like(coeff), rel)

    def _prior_offset(self, key) -> int:
        """Index of key's first dimension in the prior's H and g."""
        o = 0
        for k, d in zip(self.prior.keys, self.prior.dims):
            if k == key:
                return o
            o += d
        raise KeyError(key)

    def _reopen_prior_td(self, var: float):
        """After a clock step the prior's td is not just uncertain, it is another quantity:
        its information about td AND its coupling to the states (fitted under the old offset,
        where moving td moved the poses along their velocity) are removed by marginalising td
        out of the prior (Schur complement on its row), then td gets a fresh, independent
        prior of variance var about its current value. (Adding variance alone, Woodbury,
        keeps the coupling: measured, td then covered only 27 of 40 ms in 5 s.)"""
        pr = self.prior
        if pr is None or T(0) not in pr.keys:
            return
        o = self._prior_offset(T(0))
        h = pr.H[:, o].copy()
        hoo = float(h[o])
        if hoo > 0:
            pr.H = pr.H - np.outer(h, h) / hoo
            pr.g = pr.g - h * (pr.g[o] / hoo)
        pr.H[o, :] = 0.0
        pr.H[:, o] = 0.0
        pr.H[o, o] = 1.0 / var
        pr.g[o] = 0.0                    # centred on the current value (lin + dx of the prior)
        # the prior's residual for td is measured from its linearisation point: put that at
        # the current td so the fresh prior is centred there
        lin_th = np.asarray(pr.lin.atVector(T(0)), float).copy()
        lin_th[0] = float(self.theta()[0])
        pr.lin.update(T(0), lin_th)

    def _inflate_prior_theta(self, q: float):
        """Add variance q to td in the prior: H' = H - H e (1/q + e'He)^-1 e'H (Woodbury,
        valid for a singular H), mean unchanged."""
        pr = self.prior
        if T(0) not in pr.keys:
            return
        o = self._prior_offset(T(0))
        He = pr.H[:, o].copy()
        denom = 1.0 / q + He[o]
        pr.H = pr.H - np.outer(He, He) / denom
        pr.g = pr.g - He * (pr.g[o] / denom)

    def _attach_observations(self, kf: Keyframe):
        for j, tid in enumerate(kf.track_ids.tolist()):
            c = self.track_chunk.get(tid)
            if c is None or self.ch_state[c] == 0:
                c = self._new_chunk(tid, kf.id, self.track_point.get(tid))
                self.track_chunk[tid] = c
            kf.chunk[j] = c
        # image velocity from the neighbouring frames, never from the observation itself
        # (only needed when the td Jacobian uses measured velocities)
        if self.cfg["vision"]["velocity"] == "measured":
            self._update_velocities()

    def _update_velocities(self):
        """Image velocity of each observation from the two nearest OTHER observations of its
        track: central (k-1, k+1) when both exist, else lagged (k-2, k-1) or leading (k+1,
        k+2). A difference that contains the observation's own pixel noise correlates with
        its residual and biases td (errors in variables): measured +1.75 ms on a 0.7 px
        slalom with backward differences, ~0 with this rule."""
        win = self.window
        n = len(win)
        if n < 2:
            return
        lo = max(0, n - 4)
        maps = [None] * n
        for k in range(lo, n):
            maps[k] = {t: i for i, t in enumerate(win[k].track_ids.tolist())}
        for k in range(max(lo, n - 3), n):
            kf = win[k]
            vel = np.zeros_like(kf.xy)
            def get(j, t):
                if lo <= j < n and t in maps[j]:
                    return win[j].xy[maps[j][t]], win[j].t_cam
                return None
            for i, t in enumerate(kf.track_ids.tolist()):
                a, b = get(k - 1, t), get(k + 1, t)
                if a is None or b is None:
                    if a is not None:
                        b, a = a, get(k - 2, t)
                    elif b is not None:
                        a, b = b, get(k + 2, t)
                    if a is None or b is None:
                        continue
                dt = b[1] - a[1]
                if dt != 0:
                    vel[i] = (b[0] - a[0]) / dt
            kf.vel = vel

    # ------------------------------------------------------------------ observations
    def _triangulate_pending(self):
        vc = self.cfg["vision"]
        slot = {kf.id: w for w, kf in enumerate(self.window)}
        obs = {}
        for w, kf in enumerate(self.window):
            m = (kf.chunk >= 0) & (self.ch_state[kf.chunk] == 1)
            for j in np.nonzero(m)[0]:
                obs.setdefault(int(kf.chunk[j]), []).append((w, j))
        if not obs:
            return
        Tbc = self.T_bc()
        poses = [self.values.atPose3(X(kf.id)).compose(Tbc) for kf in self.window]
        Rwc = np.array([p.rotation().matrix() for p in poses])
        pwc = np.array([p.translation() for p in poses])
        cos_min = np.cos(np.deg2rad(vc["min_parallax_deg"]))
        gross = float(vc["presolve_gate_factor"]) * float(vc["chi2_gate"]) * max(1.0, self.residual_scale)
        for c, lst in obs.items():
            if len(lst) < 2:
                continue
            ws = np.array([w for w, _ in lst])
            xy = np.array([self.window[w].xy[j] for w, j in lst])
            d = np.einsum("nij,nj->ni", Rwc[ws], np.column_stack([xy, np.ones(len(lst))]))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            if self.ch_has_init[c]:
                P = self.ch_P[c]
            else:
                if len(lst) < 3:
                    continue
                # rays of this track seen before the window (its seed) lengthen the baseline:
                # at low speed the window alone rarely has the parallax to triangulate
                seed = self.track_seed.get(int(self.ch_track[c]))
                dd, cc = d, pwc[ws]
                if seed is not None:
                    dd = np.vstack([seed[1][None], d])
                    cc = np.vstack([seed[0][None], cc])
                if (dd @ dd.T).min() > cos_min:
                    continue        # not enough parallax yet
                A = np.eye(3)[None] - dd[:, :, None] * dd[:, None, :]
                P = np.linalg.solve(A.sum(0), np.einsum("nij,nj->i", A, cc))
            Pc = np.einsum("nji,nj->ni", Rwc[ws], P[None] - pwc[ws])  # in each camera
            zc = Pc[:, 2]
            # a point must fit the rays it was made from: a kept estimate after its chunk
            # lost observations (or a triangulation from a bad match) can sit 0.23 m from
            # the camera with a 900 px error in another frame - admitted, its 1/depth^2
            # image velocity gave td a fake 0.5 ms sigma and a 10 ms jump
            with np.errstate(divide="ignore", invalid="ignore"):
                e2 = (((Pc[:, :2] / zc[:, None] - xy) / self.sigma_n) ** 2).sum(1)
            if (zc.min() < vc["min_depth_m"] or zc.max() > vc["max_depth_m"]
                    or not np.all(e2 <= gross)):
                if self.ch_has_init[c]:
                    self.ch_has_init[c] = False   # retry from scratch
                else:
                    self.counters.chunks_rejected_depth += 1
                continue
            self.ch_P[c] = P
            self.ch_state[c] = 2

    def _build_obs(self):
        L = []
        for w, kf in enumerate(self.window):
            m = (kf.chunk >= 0) & (self.ch_state[kf.chunk] == 2)
            js = np.nonzero(m)[0]
            L.append((np.full(js.shape[0], w), js, kf))
        ws = np.concatenate([a for a, _, _ in L])
        cids = np.concatenate([kf.chunk[js] for _, js, kf in L])
        z = np.concatenate([kf.xy[js] for _, js, kf in L])
        v = np.concatenate([kf.vel[js] for _, js, kf in L])
        coeff = np.concatenate([np.repeat(kf.coeff[None], js.shape[0], 0) for _, js, kf in L])
        if "rolling_shutter" in self.theta_models:
            k = self.theta_models.index("rolling_shutter")
            coeff[:, k] = np.concatenate([kf.row_c[js] for _, js, kf in L])
        s_lin = np.concatenate([np.full(js.shape[0], kf.s_lin) for _, js, kf in L])
        row = np.concatenate([kf.row_c[js] for _, js, kf in L])
        tcam = np.concatenate([np.full(js.shape[0], kf.t_cam) for _, js, kf in L])
        tids = np.concatenate([kf.track_ids[js] for _, js, kf in L])
        uniq, lm = np.unique(cids, return_inverse=True)
        if self.cfg["vision"]["velocity"] == "predicted" and ws.size:
            v = self._predicted_velocity(ws, self.ch_P[uniq][lm])
        return dict(w=ws, cid=cids, lm=lm, uniq=uniq, z=z, v=v, coeff=coeff, s_lin=s_lin,
                    row=row, t_cam=tcam, track_id=tids,
                    kf_obs=[(w, js) for w, js, _ in L])

    def _predicted_velocity(self, ws, P_w):
        """Image velocity predicted by the state (body velocity, gyro minus bias) at each
        keyframe instant: d/dt pi(P_c). Free of pixel noise."""
        Rs, ps = self._pose_arrays(self.values)
        vw = np.array([np.asarray(self.values.atVector(V(kf.id))) for kf in self.window])
        om = np.zeros((len(self.window), 3))
        for w, kf in enumerate(self.window):
            rates = self._body_rates(kf, self.values.atConstantBias(B(kf.id)))
            if rates is not None:
                om[w] = rates[0]
        Tbc = self.T_bc()
        Rbc = Tbc.rotation().matrix()
        P_b = np.einsum("nji,nj->ni", Rs[ws], P_w - ps[ws])
        dPb = -np.cross(om[ws], P_b) - np.einsum("nji,nj->ni", Rs[ws], vw[ws])
        P_c = (P_b - Tbc.translation()) @ Rbc
        dPc = dPb @ Rbc
        z = P_c[:, 2:3]
        return dPc[:, :2] / z - P_c[:, :2] * dPc[:, 2:3] / (z * z)

    def _body_rates(self, kf: Keyframe, bias):
        """(angular rate, specific force) of the body at kf's instant, bias removed: the mean
        of the IMU samples within +-imu.rate_window_ms. Both uses (the image velocity that
        multiplies td, the state shift of a re-cut) need the SMOOTH motion: a rotor vibration
        (100+ Hz, 0.05 rad/s) in a +-6 ms mean put 20 px/s of made-up image velocity on a
        parked, vibrating platform and pulled td by 6 ms; +-25 ms averages it out and
        attenuates a 3 Hz motion by 4 %. None when there is no sample."""
        h = self.rate_window_s
        gy, ac = self.imu.window(kf.t_state - h, kf.t_state + h)
        if not gy.shape[0]:
            return None
        return gy.mean(0) - bias.gyroscope(), ac.mean(0) - bias.accelerometer()

    def _pose_arrays(self, values):
        Rs = np.empty((len(self.window), 3, 3))
        ps = np.empty((len(self.window), 3))
        for w, kf in enumerate(self.window):
            P = values.atPose3(X(kf.id))
            Rs[w] = P.rotation().matrix()
            ps[w] = P.translation()
        return Rs, ps

    def _vision(self, ob, values, P, want_jac=True, mask_lm=None, theta_free=True):
        """Whitened, robustly weighted vision terms. Returns cost and (with want_jac) the
        Schur-reduced blocks over [pose dims of all slots, global dims]."""
        Rs, ps = self._pose_arrays(values)
        Tbc = values.atPose3(C(0)) if self.ext else self.T_bc0
        sel = slice(None) if mask_lm is None else mask_lm[ob["lm"]]
        w = ob["w"][sel]
        lm = ob["lm"][sel]
        lin = reprojection(Rs[w], ps[w], Tbc.rotation().matrix(), Tbc.translation(), P[lm],
                           ob["z"][sel], ob["v"][sel], ob["coeff"][sel], ob["s_lin"][sel],
                           np.asarray(values.atVector(T(0)), float), want_jacobians=want_jac,
                           want_ext=self.ext)
        r = lin.r / self.sigma_n
        e = np.sqrt((r * r).sum(1))
        k = self.huber
        wt = np.where(e <= k, 1.0, k / np.maximum(e, 1e-12))
        cost = float(np.where(e <= k, 0.5 * e * e, k * e - 0.5 * k * k).sum())
        cost += 1e3 * float(np.sum(lin.depth < 1e-3))   # behind the camera: refuse the step
        if not want_jac:
            return cost, None
        sw = np.sqrt(wt)[:, None] / self.sigma_n
        r_w = lin.r * sw
        Jp = lin.J_pose * sw[:, :, None]
        Jl = lin.J_point * sw[:, :, None]
        Jg = lin.J_theta * sw[:, :, None]
        if not theta_free:
            Jg = np.zeros_like(Jg)
        if self.ext:
            Jg = np.concatenate([Jg, lin.J_ext * sw[:, :, None]], axis=2)
        nW = len(self.window)
        nL = P.shape[0]
        ng = self.n_glob
        D = 6 * nW + ng
        # one batched outer product per observation of M = [J_pose | J_glob | J_point | r]
        M = np.concatenate([Jp, Jg, Jl, r_w[:, :, None]], axis=2)   # (N,2,K)
        O = np.matmul(M.transpose(0, 2, 1), M)                        # (N,K,K)
        ip, ig, il, ir = slice(0, 6), slice(6, 6 + ng), slice(6 + ng, 9 + ng), 9 + ng
        # per-landmark sums (segment sums in landmark order) and per-keyframe sums
        order = np.argsort(lm, kind="stable")
        lb = np.searchsorted(lm[order], np.arange(nL + 1))
        Ol = _segment_sum(O[order], lb)
        Hll = Ol[:, il, il]
        gl = -Ol[:, il, ir]
        Bm = np.zeros((nL, D, 3))
        rows = (6 * w)[:, None] + np.arange(6)[None]
        Bm[lm[:, None], rows] = O[:, ip, il]                      # one obs per (lm, slot)
        Bm[:, 6 * nW:] = Ol[:, ig, il]
        wb = np.searchsorted(w, np.arange(nW + 1))                 # obs are in keyframe order
        Ow = _segment_sum(O, wb)
        Hxx = np.zeros((D, D))
        gx = np.zeros(D)
        for s_ in range(nW):
            sl = slice(6 * s_, 6 * s_ + 6)
            Hxx[sl, sl] = Ow[s_, ip, ip]
            Hxx[sl, 6 * nW:] = Ow[s_, ip, ig]
            Hxx[6 * nW:, sl] = Ow[s_, ig, ip]
            gx[sl] = -Ow[s_, ip, ir]
        Og = Ow.sum(0)
        Hxx[6 * nW:, 6 * nW:] = Og[ig, ig]
        gx[6 * nW:] = -Og[ig, ir]
        return cost, dict(Hll=Hll, gl=gl, Bm=Bm, Hxx=Hxx, gx=gx, lm_used=np.unique(lm))

    def _schur_vision(self, vis, lam_l=0.0):
        Hll = vis["Hll"] + lam_l * np.eye(3)[None] + 1e-9 * np.eye(3)[None]
        Hinv = _inv3(Hll)
        Bm = vis["Bm"]
        C_ = np.einsum("ldk,lkm->ldm", Bm, Hinv)                 # (L,D,3)
        D = Bm.shape[1]
        Ct = C_.transpose(1, 0, 2).reshape(D, -1)
        Bt = Bm.transpose(1, 0, 2).reshape(D, -1)
        H = vis["Hxx"] - Ct @ Bt.T
        g = vis["gx"] - np.einsum("ldm,lm->d", C_, vis["gl"])
        return H, g, Hinv

    def _vis_index(self, off):
        nW = len(self.window)
        idx = [np.arange(15 * s, 15 * s + 6) for s in range(nW)]
        idx.append(np.arange(15 * nW, 15 * nW + self.n_glob))
        return np.concatenate(idx)

    def _factor_system(self, values, off, N, factor_sel=None, exclude_tags=(), split_tag=None):
        """Normal equations of the GTSAM factors (linearised in C++). With split_tag, the
        Hessian of the factors with that tag is also returned on its own."""
        H = np.zeros((N, N))
        g = np.zeros(N)
        Hs = np.zeros((N, N)) if split_tag else None
        cost = 0.0
        for i, (f, _, tag) in enumerate(self.factors):
            if factor_sel is not None and not factor_sel[i]:
                continue
            if tag in exclude_tags:
                continue
            jf = f.linearize(values)
            A, b = jf.jacobian()
            idx = self._idx(off, list(jf.keys()))
            AtA = A.T @ A
            H[np.ix_(idx, idx)] += AtA
            if split_tag and tag == split_tag:
                Hs[np.ix_(idx, idx)] += AtA
            g[idx] += A.T @ b
            cost += 0.5 * float(b @ b)
        if split_tag:
            return H, g, cost, Hs
        return H, g, cost

    def _factor_cost(self, values):
        return sum(float(f.error(values)) for f, _, _ in self.factors)

    def _prior_system(self, values, off, N, drop_theta=False):
        H = np.zeros((N, N))
        g = np.zeros(N)
        if self.prior is None:
            return H, g, 0.0
        pr = self.prior
        dx = self._prior_dx(values)
        Hp, gp = pr.H, pr.g - pr.H @ dx
        cost = 0.5 * float(dx @ pr.H @ dx) - float(pr.g @ dx)
        idx = self._idx(off, pr.keys)
        if drop_theta and T(0) in pr.keys:
            # the prior's information about the states only (theta marginalised out)
            o = 0
            for k, d in zip(pr.keys, pr.dims):
                if k == T(0):
                    break
                o += d
            th = np.arange(o, o + self.n_theta)
            keep = np.setdiff1d(np.arange(Hp.shape[0]), th)
            Htt = Hp[np.ix_(th, th)] + 1e-12 * np.eye(len(th))
            Hk = Hp[np.ix_(keep, keep)] - Hp[np.ix_(keep, th)] @ np.linalg.solve(Htt, Hp[np.ix_(th, keep)])
            H[np.ix_(idx[keep], idx[keep])] += Hk
            return H, g, cost
        H[np.ix_(idx, idx)] += Hp
        g[idx] += gp
        return H, g, cost

    def _prior_dx(self, values):
        pr = self.prior
        out = []
        for k in pr.keys:
            if gtsam.Symbol(k).chr() in (ord("x"), ord("c")):
                out.append(pr.lin.atPose3(k).localCoordinates(values.atPose3(k)))
            elif gtsam.Symbol(k).chr() == ord("b"):
                out.append(values.atConstantBias(k).vector() - pr.lin.atConstantBias(k).vector())
            else:
                out.append(np.asarray(values.atVector(k)) - np.asarray(pr.lin.atVector(k)))
        return np.concatenate(out)

    def _prior_cost(self, values):
        if self.prior is None:
            return 0.0
        dx = self._prior_dx(values)
        return 0.5 * float(dx @ self.prior.H @ dx) - float(self.prior.g @ dx)

    # ------------------------------------------------------------------ optimisation
    def optimise(self) -> StepResult:
        t0 = time.perf_counter()
        self._triangulate_pending()
        ob = self._build_obs()
        P = self.ch_P[ob["uniq"]].copy()
        if ob["w"].size:
            # Observations that cannot be right are rejected before the solve, not only after
            # it (_reject_outliers), because one solve is enough for them to pull td:
            # - a landmark at (or behind) the camera plane of a frame that sees it (a
            #   triangulation from a bad match, a step that went too far): its predicted
            #   image velocity - the td Jacobian - grows as 1/depth^2; one such observation
            #   (476,000 px/s at 17 mm behind the camera, measured on a V1_01-like figure-8)
            #   gave td a 0.1 ms sigma and a 14 ms jump in one frame;
            # - gross mismatches: the newest frame's bad matches at its IMU-predicted pose
            #   (with 30 % bad matches td jumped 15-25 ms for one frame and back at the next,
            #   again and again), and older frames' observations of a landmark
            #   re-triangulated since the last solve. Only gross ones
            #   (vision.presolve_gate_factor x the chi-square gate): the full gate at a
            #   predicted pose rejected 10 % of a clean slalom's observations. The gate
            #   scales with the frame's own residual spread, as the clock-step test's does
            #   (_step_inliers), so a frame whose observations are ALL shifted (a clock
            #   step, a poor prediction) keeps them.
            e2, depth = self._whitened_errors(ob, P)
            near = depth < self.cfg["vision"]["min_depth_m"]
            gross = e2 > float(self.cfg["vision"]["presolve_gate_factor"]) * self._frame_gates(ob, e2)
            bad = near | gross
            if bad.any():
                self.counters.obs_rejected_depth += int(near.sum())
                self.counters.obs_rejected_chi2 += int((bad & ~near).sum())
                self._drop_observations(ob, bad)
                ob = self._build_obs()
                P = self.ch_P[ob["uniq"]].copy()
        off, N = self._layout()
        vidx = self._vis_index(off)
        th0 = 15 * len(self.window)
        free = np.ones(N, bool)
        td_idx = th0
        status = "fixed" if self.td_mode != "online" else None
        excitation = 0.0
        sigma_win = np.inf
        lam = self.lam
        values = self.values
        max_it = int(self.cfg["window"]["max_iterations"])
        max_it_moving = int(self.cfg["window"]["max_iterations_td_moving"])
        td_start = float(self.theta()[0])
        last = None
        it = -1
        while True:
            it += 1
            # while td is still moving (convergence, re-cuts) the window gets more iterations
            moving = abs(float(np.asarray(values.atVector(T(0)))[0]) - td_start) > self.recut
            if it >= (max_it_moving if moving else max_it):
                break
            self.counters.lm_iterations += 1
            cost_v, vis = self._vision(ob, values, P, theta_free=True)
            Hv, gv, _ = self._schur_vision(vis)
            Hf, gf, cost_f, Hth = self._factor_system(values, off, N, split_tag="theta_prior")
            Hp, gp, cost_p = self._prior_system(values, off, N)
            H = Hf + Hp
            g = gf + gp
            H[np.ix_(vidx, vidx)] += Hv
            g[vidx] += gv
            cost0 = cost_v + cost_f + cost_p
            if it == 0:
                sigma_win = self._window_td_sigma(values, off, N, Hv, vidx, Hf - Hth)
                excitation = (self.gate_sigma / sigma_win) ** 2 if np.isfinite(sigma_win) else 0.0
                if status is None:
                    status = "estimating" if sigma_win < self.gate_sigma else "held"
                if status not in ("estimating", "step"):
                    free[th0:th0 + self.n_theta] = False
            last = (H, g)
            last_nonvis = (Hf + Hp, gf + gp)    # reused by the clock-step test
            accepted = False
            converged = False
            for _ in range(6):
                dx, dP = self._solve(H, g, vis, free, lam, vidx, N)
                if dx is None:
                    lam *= 10
                    continue
                new_values = values.retract(self._to_vv(dx, off))
                new_P = P + dP
                cost1 = self._vision(ob, new_values, new_P, want_jac=False)[0] + self._factor_cost(new_values) + self._prior_cost(new_values)
                if cost1 <= cost0:
                    values, P = new_values, new_P
                    lam = max(lam / 10, LM_LAMBDA_MIN)
                    accepted = True
                    converged = (cost0 - cost1) < 1e-4 * max(cost0, 1.0)
                    break
                lam *= 10
            if not accepted or converged or np.abs(dx).max() < 1e-7:
                break
        self.values = values
        self.lam = min(max(lam, LM_LAMBDA_MIN), LM_LAMBDA_MAX)
        self.ch_P[ob["uniq"]] = P
        e2, depth = self._whitened_errors(ob, P)     # once, for the step test and the gate
        if status == "estimating" and self.cfg["td"]["detect_steps"]:
            ob_in, P_in = self._step_inliers(ob, P, e2)
            if self._clock_step(ob_in, values, P_in, last_nonvis):
                status = "step"
        self._reject_outliers(ob, e2, depth)
        self.times.linearise_optimise += time.perf_counter() - t0
        # report
        th = self.theta()
        H, _ = last
        cov_idx = np.arange(th0, th0 + self.n_theta)
        # marginal covariances: newest pose (GTSAM tangent [rot, trans], body frame) and,
        # when estimating, the time parameters (when held they come from the prior alone)
        pose_idx = np.arange(th0 - 15, th0 - 9)
        fi = np.nonzero(free)[0]
        pos = {int(k): i for i, k in enumerate(fi)}
        want = [pos[i] for i in pose_idx] + ([pos[i] for i in cov_idx] if status in ("estimating", "step") else [])
        n_th = len(want) - 6
        # the camera-IMU extrinsic's marginal sigma (GTSAM tangent [rot rad, trans m]) when it is a state
        ext_idx = [th0 + self.n_theta + j for j in range(6)] if self.ext else []
        n_ext = 0
        if ext_idx and all(i in pos for i in ext_idx):
            want += [pos[i] for i in ext_idx]
            n_ext = 6
        # in the start window: the newest velocity's marginal (its sigma along the motion,
        # relative to the speed, says how well the scale is known now)
        vel_idx = [int(i) for i in np.arange(th0 - 9, th0 - 6)]
        watch_v = self.t_start is not None and all(i in pos for i in vel_idx)
        if watch_v:
            want += [pos[i] for i in vel_idx]
        try:
            Hfree = H[np.ix_(fi, fi)] + 1e-12 * np.eye(fi.size)
            E = np.zeros((fi.size, len(want)))
            E[want, np.arange(len(want))] = 1.0
            cols = scipy.linalg.cho_solve(scipy.linalg.cho_factor(Hfree, check_finite=False), E, check_finite=False)
            Hinv = cols[want]                     # the covariance block of `want`
            pose_cov = Hinv[:6, :6]
        except (np.linalg.LinAlgError, ValueError):
            Hinv, pose_cov = None, np.full((6, 6), np.nan)
        if Hinv is not None and n_ext:
            e = slice(6 + n_th, 6 + n_th + n_ext)
            self.ext_sigma = np.sqrt(np.clip(np.diag(Hinv[e, e]), 0, None))
        if watch_v and Hinv is not None:
            self._maybe_end_start_window(Hinv[-3:, -3:])
        if status in ("estimating", "step") and Hinv is not None:
            Sig = Hinv[6:6 + n_th, 6:6 + n_th]
            self.last_good_td = float(th[0])
        else:
            Sig = self._prior_theta_cov()
        sig = np.sqrt(np.clip(np.diag(Sig), 0, None))
        if status == "fixed":
            sig[0] = 0.0
        self.status = status
        self._theta_hist.append((float(self.window[-1].t_cam), th.copy()))
        if len(self._theta_hist) > 4 * self.W:
            del self._theta_hist[0]
        self._maybe_recut()
        n_obs = int(ob["w"].size)
        v_rms = float(np.sqrt(2.0 * cost_v / n_obs)) if n_obs and last is not None else float("nan")
        return StepResult(self.window[-1].t_state, float(th[0]), float(sig[0]), float(excitation), status, th, sig,
                          pose_cov, v_rms)

    def _split_td(self, ob, values, P, k: int, nonvis):
        """Test of a td change inside the window: the newest k frames get a td of their own,
        td + delta, and delta is estimated with everything else (poses, landmarks, td, the
        prior) free: the vision at the converged state, the IMU/static factors and the prior
        as linearised in the last iteration (nonvis = (H, g); one step away, and re-building
        them costs a GTSAM linearisation per frame). Returns (delta, sigma) in seconds.
        (The window-alone td step is no test for this: a single td for a window that
        straddles a step explains neither side, and the poses absorb the step instead.)"""
        nW = len(self.window)
        if nW < k + 3:
            return 0.0, np.inf
        newest = np.zeros(nW, bool)
        newest[-k:] = True
        ob2 = dict(ob)
        ob2["coeff"] = np.column_stack([ob["coeff"], ob["coeff"][:, 0] * newest[ob["w"]]])
        th = np.asarray(values.atVector(T(0)), float)
        vals2 = gtsam.Values(values)
        vals2.update(T(0), np.r_[th, 0.0])
        self.n_glob += 1
        try:
            _, vis = self._vision(ob2, vals2, P)
        finally:
            self.n_glob -= 1
        Hv, gv, _ = self._schur_vision(vis)
        off, N = self._layout()
        vidx = self._vis_index(off)
        # the augmented vision dims are [poses, theta, delta, ext]: delta goes to index N
        nv = Hv.shape[0]
        d_pos = 6 * nW + self.n_theta
        idx = np.empty(nv, np.int64)
        base = [i for i in range(nv) if i != d_pos]
        idx[base] = vidx
        idx[d_pos] = N
        H = np.zeros((N + 1, N + 1))
        g = np.zeros(N + 1)
        H[:N, :N] = nonvis[0]
        g[:N] = nonvis[1]
        H[np.ix_(idx, idx)] += Hv
        g[idx] += gv
        h = H[:N, N]
        A = H[:N, :N] + 1e-9 * np.eye(N) * max(1.0, float(np.trace(H[:N, :N])) / N)
        try:
            x = np.linalg.solve(A, np.column_stack([h, g[:N]]))
        except np.linalg.LinAlgError:
            return 0.0, np.inf
        info = float(H[N, N] - h @ x[:, 0])
        if not info > 0:
            return 0.0, np.inf
        delta = float((g[N] - h @ x[:, 1]) / info)
        return delta, float(1.0 / np.sqrt(info))

    def _clock_step(self, ob, values, P, nonvis) -> bool:
        """A step of the camera-IMU offset (a PTP/NTP correction, a driver restart) is not
        drift: the random walk allows microseconds. The newest td.step_frames frames are given
        a td of their own (``_split_td``); when it differs from the window's by more than
        td.step_k sigma and td.step_min_ms in td.step_count consecutive frames, a step is
        declared at the first of those newest frames: the frames before it keep the old
        offset, td is re-opened (see ``_reopen_prior_td``)."""
        tc = self.cfg["td"]
        if self._step_cooldown > 0:          # the window still holds pre-step frames
            self._step_cooldown -= 1
            return False
        k = int(tc["step_frames"])
        delta, sig = self._split_td(ob, values, P, k, nonvis)
        # evidence only from newest frames that pin their own td as well as the gate asks of
        # the window, and only within the linearisation's reach (image velocity x delta): a
        # parked, vibrating platform once gave delta = 12 s at sigma 12 ms (a false step)
        measurable = sig <= self.gate_sigma and abs(delta) <= float(tc["step_max_ms"]) * 1e-3
        big = (measurable and abs(delta) > float(tc["step_k"]) * sig
               and abs(delta) > float(tc["step_min_ms"]) * 1e-3)
        if not big or (self._step_hist and np.sign(delta) != self._step_hist[-1][0]):
            self._step_hist = []
        if not big:
            return False
        self._step_hist.append((float(np.sign(delta)), self.window[-k].t_cam, delta, sig))
        if len(self._step_hist) < int(tc["step_count"]):
            return False
        # where the step is: the newest frames at the first sighting straddle it (the
        # step may be only in the newest of them: on a 1.2 m/s figure-8 the onset was put
        # 0.14 s, 2 frames, early, and those pre-step frames took the new offset). The
        # change point is the split whose own td explains the most (largest
        # (delta/sigma)^2, the likelihood-ratio statistic) among the frames of the
        # sightings.
        n_split = min(k + len(self._step_hist) - 1, len(self.window) - 3)
        best, onset = -1.0, self._step_hist[0][1]
        for kk in range(1, n_split + 1):
            d_k, s_k = self._split_td(ob, values, P, kk, nonvis)
            if np.isfinite(s_k) and np.sign(d_k) == np.sign(delta) and (d_k / s_k) ** 2 > best:
                best, onset = (d_k / s_k) ** 2, self.window[-kk].t_cam
        self._step_hist = []
        self._step_cooldown = 2 * self.W
        self.steps.append({"t_s": float(self.window[-1].t_state), "onset_t_cam_s": float(onset),
                           "innovation_s": float(delta), "window_sigma_s": float(sig)})
        self.counters.clock_steps += 1
        # the offset the pre-step frames were taken with is the one from before any post-step
        # frame entered: the solves since then pulled the single td of the straddling window
        # (measured: -11.5 -> -6.5 ms in the 4 frames before a -40 ms step was declared), and
        # freezing them there put the new td 5 ms short for the rest of the run
        pre = [th for t, th in self._theta_hist if t < onset - 1e-9]
        th_pre = pre[-1] if pre else self.theta()
        self.steps[-1]["td_before_s"] = float(th_pre[0])
        self._freeze_before(onset, th_pre)
        self._reopen_prior_td((float(tc["step_sigma_ms"]) * 1e-3) ** 2)
        return True

    def retract_steps_since(self, t_bad: float, t_fail: float, why: str):
        """Mark the clock steps detected at or after t_bad as retracted: they were found in an
        estimate that failed at t_fail (vio.health's reason why) and is thrown away. They
        stay in self.steps (the summary lists them with the reason) but are not steps."""
        for sp in self.steps:
            if "retracted" not in sp and sp["t_s"] >= t_bad:
                sp["retracted"] = (f"the estimate failed {t_fail - sp['t_s']:.2f} s later "
                                   f"({why}): found in the diverging estimate, not a clock step")

    def _prior_theta_cov(self):
        if self.prior is None or T(0) not in self.prior.keys:
            s = self.cfg["td"]["prior_sigma_ms"] * 1e-3
            return np.eye(self.n_theta) * s * s
        pr = self.prior
        o = 0
        for k, d in zip(pr.keys, pr.dims):
            if k == T(0):
                break
            o += d
        n = pr.H.shape[0]
        Hr = pr.H + 1e-9 * np.eye(n)
        E = np.zeros((n, self.n_theta))
        E[o:o + self.n_theta] = np.eye(self.n_theta)
        return np.linalg.solve(Hr, E)[o:o + self.n_theta]

    def _window_td_sigma(self, values, off, N, Hv, vidx, Hf):
        """Marginal sigma of td from the window's own information: vision + IMU + static
        factors + the prior with its theta information removed. It sees td's correlation
        with poses and landmarks, so a straight constant-speed drive (where a time shift is
        a position shift) gives a large sigma however fast the features move."""
        Hp, _, _ = self._prior_system(values, off, N, drop_theta=True)
        H = Hf + Hp
        H[np.ix_(vidx, vidx)] += Hv
        th0 = 15 * len(self.window)
        # The other time parameters (exposure slope, drift rate, line time) are conditioned
        # on, not marginalised: inside one window they are collinear with td (exposure and
        # t - t_ref barely change in half a second), and the question the gate asks is how
        # well this window pins the CURRENT time shift. Their own information accumulates
        # in the prior as exposure and time vary. The extrinsic stays in (marginalised).
        keep = np.setdiff1d(np.arange(H.shape[0]), np.arange(th0 + 1, th0 + self.n_theta))
        H = H[np.ix_(keep, keep)]
        n = H.shape[0]
        reg = 1e-10 * max(1.0, float(np.trace(H)) / n)
        e = np.zeros(n)
        e[th0] = 1.0
        try:
            x = np.linalg.solve(H + reg * np.eye(n), e)
        except np.linalg.LinAlgError:
            return np.inf
        var = float(x[th0])
        return float(np.sqrt(var)) if var > 0 else np.inf

    def _solve(self, H, g, vis, free, lam, vidx, N):
        Hd = H + lam * np.diag(np.maximum(np.diag(H), 1e-6))
        fi = np.nonzero(free)[0]
        try:
            cf = scipy.linalg.cho_factor(Hd[np.ix_(fi, fi)], check_finite=False)
        except np.linalg.LinAlgError:
            return None, None
        dx = np.zeros(N)
        dx[fi] = scipy.linalg.cho_solve(cf, g[fi], check_finite=False)
        # landmark back-substitution with the same damping
        Hll = vis["Hll"] + lam * np.einsum("lii->li", vis["Hll"])[:, :, None] * np.eye(3)[None] + 1e-9 * np.eye(3)[None]
        rhs = vis["gl"] - np.einsum("ldm,d->lm", vis["Bm"], dx[vidx])
        dP = np.einsum("lij,lj->li", _inv3(Hll), rhs)
        return dx, dP

    def _to_vv(self, dx, off):
        vv = gtsam.VectorValues()
        for k, (o, d) in off.items():
            vv.insert(k, dx[o:o + d])
        return vv

    def _whitened_errors(self, ob, P):
        """Per observation: the whitened squared reprojection error (2 dof) at the current
        state, and the depth."""
        Rs, ps = self._pose_arrays(self.values)
        Tbc = self.T_bc()
        lin = reprojection(Rs[ob["w"]], ps[ob["w"]], Tbc.rotation().matrix(), Tbc.translation(), P[ob["lm"]],
                           ob["z"], ob["v"], ob["coeff"], ob["s_lin"], self.theta(), want_jacobians=False)
        return ((lin.r / self.sigma_n) ** 2).sum(1), lin.depth

    def _frame_gates(self, ob, e2):
        """Per observation, the chi-square gate scaled by its frame's own residual spread
        (median of a 2-dof chi-square is 1.386)."""
        gate = np.zeros(e2.shape)
        for w in np.unique(ob["w"]):
            m = ob["w"] == w
            gate[m] = self.cfg["vision"]["chi2_gate"] * max(1.0, float(np.median(e2[m])) / 1.386)
        return gate

    def _step_inliers(self, ob, P, e2):
        """The observations the clock-step test uses: in each frame, those within the outlier
        gate of that frame's own residual spread. A step shifts every observation of the
        newest frames together (their spread grows, they stay in); a bad match stands out
        from its frame. Why: with 30 % bad matches (an id switch stays on the wrong feature
        for frames) the newest frames' own td was pulled 18-51 ms away twice in a row, a
        false step; the window-wide gate of _reject_outliers would instead drop the very
        observations that carry a real step."""
        keep = e2 <= self._frame_gates(ob, e2)
        if keep.all():
            return ob, P
        sub = {k: ob[k][keep] for k in ("w", "cid", "z", "v", "coeff", "s_lin", "row", "t_cam",
                                        "track_id")}
        uniq, lm = np.unique(sub["cid"], return_inverse=True)
        sub.update(uniq=uniq, lm=lm)
        return sub, P[np.searchsorted(ob["uniq"], uniq)]

    def _reject_outliers(self, ob, e2, depth):
        # The gate scales with the window's robust residual spread (median of a 2-dof
        # chi-square is 1.386): a systematic model error, e.g. a wrong fixed td at speed,
        # inflates every residual, and a fixed gate would then reject most of the good
        # observations and let the IMU drift away - an outlier gate is for outliers.
        scale = max(1.0, float(np.median(e2)) / 1.386) if e2.size else 1.0
        self.residual_scale = scale
        bad = (e2 > self.cfg["vision"]["chi2_gate"] * scale) | (depth < self.cfg["vision"]["min_depth_m"])
        if bad.any():
            self.counters.obs_rejected_chi2 += int(bad.sum())
            self._drop_observations(ob, bad)

    def _drop_observations(self, ob, bad):
        """Take the observations `bad` of `ob` out of their chunks for good; chunks left with
        fewer than 2 observations go back to pending (re-triangulated later)."""
        for n in np.nonzero(bad)[0]:
            w = int(ob["w"][n])
            kf = self.window[w]
            j = np.nonzero(kf.chunk == ob["cid"][n])[0]
            kf.chunk[j] = -1
        cnt = np.bincount(ob["lm"][~bad], minlength=len(ob["uniq"]))
        for li in np.nonzero(cnt < 2)[0]:
            c = ob["uniq"][li]
            self.ch_state[c] = 1

    # ------------------------------------------------------------------ re-cutting
    def _maybe_recut(self):
        th = self.theta()
        moved = [abs(float(kf.coeff @ th) - kf.s_lin) for kf in self.window]
        if max(moved) <= self.recut:
            return
        self.counters.recuts += 1
        t0 = time.perf_counter()
        for kf in self.window:
            s_new = float(kf.coeff @ th)
            d = s_new - kf.s_lin
            if d == 0.0:
                continue
            # move the state along its own motion to the new instant
            pose = self.values.atPose3(X(kf.id))
            vel = np.asarray(self.values.atVector(V(kf.id)))
            bias = self.values.atConstantBias(B(kf.id))
            rates = self._body_rates(kf, bias)
            if rates is not None:
                w_b, a_b = rates
            else:
                w_b = np.zeros(3); a_b = -pose.rotation().unrotate(self.gravity)
            Rm = pose.rotation().matrix()
            acc_w = Rm @ a_b + self.gravity
            new_pose = gtsam.Pose3(pose.rotation().compose(gtsam.Rot3.Expmap(w_b * d)), pose.translation() + vel * d + 0.5 * acc_w * d * d)
            self.values.update(X(kf.id), new_pose)
            self.values.update(V(kf.id), vel + acc_w * d)
            if self.prior is not None and X(kf.id) in self.prior.keys:
                # the prior's linearisation point moves by exactly the state's shift, so that
                # the prior's dx is unchanged (with the 1/2 a d^2 term: without it a 50 ms
                # re-cut at 5 m/s^2 leaves a fake 6 mm prior residual)
                lp = self.prior.lin.atPose3(X(kf.id))
                self.prior.lin.update(X(kf.id), gtsam.Pose3(
                    lp.rotation().compose(gtsam.Rot3.Expmap(w_b * d)),
                    lp.translation() + vel * d + 0.5 * acc_w * d * d))
                self.prior.lin.update(V(kf.id), np.asarray(self.prior.lin.atVector(V(kf.id))) + acc_w * d)
            kf.s_lin = s_new
        # rebuild the IMU factors between window keyframes
        ids = {kf.id: kf for kf in self.window}
        new = []
        for f, kids, tag in self.factors:
            if tag == "imu":
                a, b = sorted(kids)
                f = self._imu_factor(ids[a], ids[b])[0]
            new.append((f, kids, tag))
        self.factors = new
        self.times.preintegration += time.perf_counter() - t0

    # ------------------------------------------------------------------ marginalisation
    def window_size(self) -> int:
        """Keyframes the window keeps now: window.size, or up to window.start_size while the
        newest state is less than window.start_span_s after the first state of an
        initialisation from motion. There the estimate knows least: the scale is known to
        10-25 %, and on gentle motion only seconds later is it known better; a fixed-lag
        window writes those poses as it marginalises them, so the first seconds are kept
        until the data has pinned them (measured on a 1.2 m/s figure-8 started in motion:
        0.5 m of error over the first 4 s with a 10-keyframe window). A static start knows
        its velocity, zero, and so its scale: no start window."""
        wc = self.cfg["window"]
        if self.t_start is not None and self.window:
            if self.window[-1].t_state - self.t_start < float(wc["start_span_s"]):
                return max(self.W, int(wc["start_size"]))
            self.start_window_s = float(wc["start_span_s"])
            self.t_start = None
        return self.W

    def _maybe_end_start_window(self, cov_v: np.ndarray):
        """End the start window early once the newest velocity's sigma along the motion is
        below window.start_exit_rel_sigma of the speed: the scale is pinned, and a longer
        window only costs time (a 2 m/s figure-8 or a shake knows it within a second or two)."""
        wc = self.cfg["window"]
        v = np.asarray(self.values.atVector(V(self.window[-1].id)), float)
        sp = float(np.linalg.norm(v))
        if sp < float(wc["start_exit_min_speed_m_s"]):
            return
        u = v / sp
        rel = float(np.sqrt(max(u @ cov_v @ u, 0.0))) / sp
        if rel < float(wc["start_exit_rel_sigma"]):
            self.start_window_s = float(self.window[-1].t_state - self.t_start)
            self.t_start = None

    def window_full(self) -> bool:
        return len(self.window) > self.window_size()

    def marginalise_oldest(self):
        t0 = time.perf_counter()
        kf0 = self.window[0]
        holding = self.td_mode == "online" and self.status != "estimating" and self.prior is not None
        var_before = float(self._prior_theta_cov()[0, 0]) if holding else None
        off, N = self._layout()
        vidx = self._vis_index(off)
        sel = [(kf0.id in kids) or (len(kids) == 0) for _, kids, _ in self.factors]
        Hf, gf, _ = self._factor_system(self.values, off, N, factor_sel=sel)
        Hp, gp, _ = self._prior_system(self.values, off, N)
        H = Hf + Hp
        g = gf + gp
        # vision: chunks whose first keyframe is kf0 (active ones are consumed)
        ob = self._build_obs()
        if ob["uniq"].size:
            consumed = (self.ch_first[ob["uniq"]] == kf0.id)
            if consumed.any():
                P = self.ch_P[ob["uniq"]]
                _, vis = self._vision(ob, self.values, P, mask_lm=consumed,
                                      theta_free=(self.status == "estimating"))
                keep_l = vis["lm_used"]
                for k in ("Hll", "gl", "Bm"):
                    vis[k] = vis[k][keep_l]
                Hv, gv, _ = self._schur_vision(vis)
                H[np.ix_(vidx, vidx)] += Hv
                g[vidx] += gv
                self._record_residuals(ob, P, consumed)
                for c in ob["uniq"][consumed]:
                    self.track_point[int(self.ch_track[c])] = self.ch_P[c].copy()
                    self.ch_state[c] = 0
                    self.counters.chunks_consumed += 1
        # pending chunks anchored at kf0 lose that observation and stay pending
        pend = (kf0.chunk >= 0) & (self.ch_state[kf0.chunk] == 1)
        self.counters.obs_unused_pending += int(pend.sum())
        if pend.any():
            pose0 = self.values.atPose3(X(kf0.id)).compose(self.T_bc())
            R0, c0 = pose0.rotation().matrix(), pose0.translation()
            for j in np.nonzero(pend)[0]:
                t = int(kf0.track_ids[j])
                if t not in self.track_seed:      # keep the oldest ray: the longest baseline
                    d0 = R0 @ np.r_[kf0.xy[j], 1.0]
                    self.track_seed[t] = (c0.copy(), d0 / np.linalg.norm(d0))
        for c in kf0.chunk[pend]:
            self.ch_first[c] = self.window[1].id
            self.ch_has_init[c] = self.ch_has_init[c] or (int(self.ch_track[c]) in self.track_point)
            if int(self.ch_track[c]) in self.track_point:
                self.ch_P[c] = self.track_point[int(self.ch_track[c])]
        m = np.arange(0, 15)
        k = np.arange(15, N)
        Hmm = H[np.ix_(m, m)] + 1e-9 * np.eye(15)
        Hkm = H[np.ix_(k, m)]
        S = np.linalg.solve(Hmm, np.column_stack([Hkm.T, g[m]]))
        Hn = H[np.ix_(k, k)] - Hkm @ S[:, :-1]
        gn = g[k] - Hkm @ S[:, -1]
        Hn = 0.5 * (Hn + Hn.T)
        keys, dims = [], []
        lin = gtsam.Values()
        for kf in self.window[1:]:
            for key, d in ((X(kf.id), 6), (V(kf.id), 3), (B(kf.id), 6)):
                keys.append(key); dims.append(d)
        keys.append(T(0)); dims.append(self.n_theta)
        if self.ext:
            keys.append(C(0)); dims.append(6)
        for key in keys:
            sym = gtsam.Symbol(key).chr()
            if sym in (ord("x"), ord("c")):
                lin.insert(key, self.values.atPose3(key))
            elif sym == ord("b"):
                lin.insert(key, self.values.atConstantBias(key))
            else:
                lin.insert(key, np.asarray(self.values.atVector(key)))
        self.prior = Prior(keys, dims, Hn, gn, lin)
        if holding:
            # While held, td must not be learnt - not even through its correlation with
            # states that the zero-velocity anchor pins: its variance may only grow.
            var_after = float(self._prior_theta_cov()[0, 0])
            if var_after < var_before:
                self._inflate_prior_theta(var_before - var_after)
        self.factors = [f for f, s in zip(self.factors, sel) if not s]
        self._finish(kf0)
        for key in (X(kf0.id), V(kf0.id), B(kf0.id)):
            self.values.erase(key)
        self.window.pop(0)
        self._forget_gone_tracks()
        self.times.marginalise += time.perf_counter() - t0

    def _forget_gone_tracks(self):
        """Drop the point and seed ray of tracks no window frame observes any more (a track id
        is not reused once its track ends): without this the two dicts grew by ~2.5 MB per
        minute of a 150-track sequence, for tracks long gone."""
        if not self.window:
            return
        live = set(np.concatenate([kf.track_ids for kf in self.window]).tolist())
        for d in (self.track_point, self.track_seed, self.track_chunk):
            if len(d) > len(live):
                for t in [t for t in d if t not in live]:
                    del d[t]
        self._compact_chunks()

    def _compact_chunks(self):
        """Renumber the chunks still referenced (by a window frame's observation, a track's
        current chunk, or not yet consumed) to 0..n-1 once the dead ones are most of the
        table: the per-chunk arrays otherwise grew by ~13,000 chunks a minute for good."""
        n = self.n_chunks
        if n < 4096:
            return
        refs = [kf.chunk[kf.chunk >= 0] for kf in self.window]
        refs.append(np.fromiter(self.track_chunk.values(), np.int64, len(self.track_chunk)))
        refs.append(np.nonzero(self.ch_state[:n] != 0)[0])
        live = np.unique(np.concatenate(refs))
        if 4 * live.size > n:
            return
        remap = np.full(n, -1, np.int64)
        remap[live] = np.arange(live.size)
        for name in ("ch_P", "ch_state", "ch_first", "ch_track", "ch_has_init"):
            a = getattr(self, name)
            a[:live.size] = a[live]
        for kf in self.window:
            m = kf.chunk >= 0
            kf.chunk[m] = remap[kf.chunk[m]]
        self.track_chunk = {t: int(remap[c]) for t, c in self.track_chunk.items()}
        self.n_chunks = int(live.size)

    def _record_residuals(self, ob, P, lm_mask):
        """Final residuals of observations leaving the window, for `vio diagnose`."""
        sel = lm_mask[ob["lm"]]
        if not sel.any():
            return
        Rs, ps = self._pose_arrays(self.values)
        Tbc = self.T_bc()
        w = ob["w"][sel]
        lin = reprojection(Rs[w], ps[w], Tbc.rotation().matrix(), Tbc.translation(), P[ob["lm"][sel]],
                           ob["z"][sel], ob["v"][sel], ob["coeff"][sel], ob["s_lin"][sel], self.theta(),
                           want_jacobians=False)
        self.residual_sink(np.column_stack([ob["t_cam"][sel], ob["track_id"][sel], ob["row"][sel],
                                                  ob["z"][sel], ob["v"][sel], lin.r, lin.depth]))

    def _finish(self, kf: Keyframe):
        """kf's pose is final: write it and the dropped frames that hang on it."""
        P = self.values.atPose3(X(kf.id))
        self.finished_poses.append((kf.t_state, P))
        th = self.theta()
        for t_cam, coeff, rel in self._dropped_rel.pop(kf.id, []):
            # its instant with the time parameters as they are now (td may have moved since)
            self.finished_poses.append((t_cam + float(coeff @ th), P.compose(rel)))

    def flush(self):
        for kf in self.window:
            self._finish(kf)
        self.window = []

    def newest_pose(self) -> gtsam.Pose3:
        return self.values.atPose3(X(self.window[-1].id))
