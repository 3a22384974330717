"""The estimator: the window's states and factors, and the three things done to them each
frame - add a keyframe, optimise, marginalise the oldest.

Owns: the GTSAM values of the window (X pose, V velocity, B bias per keyframe; T(0) the time
parameters; C(0) the camera extrinsic when estimated), the list of factors with the
keyframes they touch, the prior (vio.estimator.prior), the landmarks (vio.estimator.landmarks)
and the results written so far (finished poses, residual records). Each part's maths lives
in its own module: the IMU term, the vision term, the prior, the time model, stillness, the
keyframe policy, the solver; this module wires them together and is the one the pipeline
talks to (the public methods and properties below; nothing starting with an underscore).
"""
from __future__ import annotations

import copy
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, L, T, V, X

from vio.factors.imu import ImuBuffer

from . import window as win
from .imu_term import ImuTerm
from .factor_set import FactorSet
from .keyframes import DroppedFrame, StartWindow, TdSigmaGate, TdWindow, bend_dropped, keep_as_keyframe
from .landmarks import ACTIVE, PENDING, Landmarks
from .linalg import inv3
from .prior import Prior, marginal_prior
from .recut import recut_window
from .satellites import Satellite, frame_map, frame_poses
from .satellites import layout as sat_layout
from .satellites import velocities as sat_velocities
from .results import Counters, StageTimes, StepResult
from .solver import Linearised, levenberg_marquardt, marginal_cov, newest_marginals
from .stillness import Stillness
from .steps import ClockSteps, freeze_before, split_td
from .timemodel import TimeModel, window_td_sigma
from .vision import LANDMARK_RIDGE, VisionTerm, measured_image_velocities, predicted_image_velocity
from .window import STATE_DIM, Keyframe

# The gauge of the first keyframe: position and yaw are unobservable in VIO, so they are fixed
# (1e-4: tight, not a hard constraint that would make the system singular in a solver that
# needs a positive-definite Hessian); roll and pitch come from gravity, known to ~0.6 deg at a
# static start (0.1 m/s^2 accelerometer bias / g) and ~1.1 deg from a motion alignment.
GAUGE_SIGMA_POS_YAW = 1e-4          # [m], [rad]
GAUGE_SIGMA_ROLL_PITCH_STATIC = 0.01   # [rad]
GAUGE_SIGMA_ROLL_PITCH_MOTION = 0.02   # [rad]
# a motion start knows its velocity less well than a static one: its prior sigma is this x
# init.velocity_sigma
MOTION_VELOCITY_SIGMA_FACTOR = 10


# a satellite's IMU terms are recomputed at its keyframe's bias when that moved by more
# than this since (accelerometer [m/s^2], gyro [rad/s]): over a 0.5 s keyframe interval
# 5e-3 m/s^2 is 0.2 mm, 2e-4 rad/s 0.1 mrad (0.05 px), below the pixel noise
SAT_BIAS_REFRESH = (5e-3, 2e-4)

# a frame is propagated instead of solved (window.max_iterations_not_keyframe = 0) only once
# td is known to this: a td error of 1 ms moves a feature by 1 ms x its image velocity, 0.3
# px at 300 px/s, within the pixel noise, so the frame's own solve would hardly move td
PROPAGATE_MAX_TD_SIGMA_S = 1e-3


class Estimator:
    def __init__(self, cfg: dict, imu: ImuBuffer, imu_calib, T_bc: np.ndarray, focal: float,
                 theta_models: list[str], estimate_extrinsics: bool, td_init_s: float,
                 td_mode: str, t_drift_ref: float = 0.0):
        self._init_args = (cfg, imu, imu_calib, T_bc, focal, theta_models, estimate_extrinsics,
                           td_init_s, td_mode, t_drift_ref)
        self.cfg = cfg
        self.imu_term = ImuTerm(cfg["imu"], imu, imu_calib)
        self.tm = TimeModel(cfg, theta_models, td_mode, td_init_s, t_drift_ref)
        self.clock = ClockSteps(cfg["td"], self.tm.gate_sigma)
        self.T_bc0 = gtsam.Pose3(np.asarray(T_bc, float))
        self.ext = bool(estimate_extrinsics)
        self.n_glob = self.tm.n + (6 if self.ext else 0)
        self.td_mode = td_mode
        self.vision = VisionTerm(cfg["vision"], focal, self.tm.models, self.ext)
        self.lmk = Landmarks(cfg["vision"])
        self.still = Stillness(cfg["static"])
        self.focal = focal
        self.W = int(cfg["window"]["size"])
        self.start = StartWindow(cfg["window"])
        self.tdwin = TdWindow(cfg["window"], td_mode == "online")

        self.values = gtsam.Values()
        self.values.insert(T(0), self.tm.initial(td_init_s))
        if self.ext:
            self.values.insert(C(0), self.T_bc0)
        self.window: list[Keyframe] = []
        # satellite frames (window.satellites): dropped frames whose observations stay,
        # their poses tied to the keyframes around them (vio.estimator.satellites)
        self.sats: list[Satellite] = []
        self._lay = None                 # (key, Layout) of the satellites (_layout_frames)
        self._gyro_means = None          # (frame instants, means, which exist) (_frame_gyro_means)
        self._sat_version = 0            # bumped when a satellite's terms or parents change
        # ... while td is estimated online and known to less than satellites_td_sigma_ms
        # (their observations cost CPU: a 1.0 m/s slalom keeps 1 frame in 6 as keyframe)
        self.use_sats = bool(cfg["window"]["satellites"]) and td_mode == "online"
        self.satgate = TdSigmaGate(float(cfg["window"]["satellites_td_sigma_ms"]) * 1e-3)
        # kept landmarks (window.kept_landmarks): the keys k of the points L(k) in the values
        # and the prior, in layout order (vio.estimator.landmarks)
        self.kept: list[int] = []
        self.max_kept = int(cfg["window"]["kept_landmarks"])
        self.kept_sigma_rel = float(cfg["window"]["kept_max_sigma_rel"])
        self.fej = bool(cfg["window"]["fej"])
        self.factors = FactorSet()
        self.prior: Prior | None = None
        self.next_id = 0
        self.counters = Counters()
        self.times = StageTimes()
        self.status = "held"
        self.ext_sigma = None     # marginal sigma of the extrinsic ([rot rad, trans m]) when estimated
        self.finished_poses: list = []   # (t_state, Pose3) of keyframes that left the window
        # dropped (non-key) frames: kept relative to the keyframe before them and written when
        # that keyframe is final, so the trajectory is one consistent estimate, not a mix of
        # 1-frame-old poses (dropped) and window-refined ones (keyframes): a sawtooth of
        # several cm between neighbours when the window corrects a drift
        # (and bent, when written, to where the frame after them is by then: _finish)
        self._pending_dropped = None     # (final pose, entries) of the keyframe finished last
        self._dropped_rel: dict = {}     # keyframe id -> [DroppedFrame] hanging on it
        self.lam = cfg["window"]["lm_lambda0"]
        # clock steps: when the caller can roll the window back (snapshot/restore), a step
        # found is only reported (found_step) and applied at its onset (apply_step) on a
        # state from before the onset frame entered; otherwise it is applied where found
        self.rollback_steps = False
        self.found_step = None           # (onset t_cam, step record) found by the last optimise
        self._step_next = False          # the next solve is the first after a step: td free
        # frames the next one drops as no keyframe are IMU-propagated, not solved
        # (window.max_iterations_not_keyframe = 0): the newest solved state's joint
        # covariance (keyframe id, 15x15 [pose, velocity, bias]) and last result they start from
        self._newest_cov = None
        self._last_result: StepResult | None = None
        self._newest_unsolved = False
        self._td_settled = False         # the last solve moved td by less than td.settled_threshold_ms
        self.residual_log: list = []
        # where the final residuals of observations leaving the window go (rows of 10
        # floats, VisionTerm.residual_rows): kept in memory unless the caller streams them
        self.residual_sink = self.residual_log.append

    # ------------------------------------------------------------------ public state
    @property
    def theta_models(self) -> list:
        return self.tm.models

    @property
    def n_theta(self) -> int:
        return self.tm.n

    @property
    def last_good_td(self) -> float:
        return self.tm.last_good_td

    @property
    def steps(self) -> list:
        """Clock steps found (ClockSteps.detect records), retracted ones included."""
        return self.clock.steps

    @property
    def gravity(self) -> np.ndarray:
        return self.imu_term.gravity

    @property
    def params(self):
        return self.imu_term.params

    def theta(self) -> np.ndarray:
        return np.asarray(self.values.atVector(T(0)), float)

    def T_bc(self) -> gtsam.Pose3:
        return self.values.atPose3(C(0)) if self.ext else self.T_bc0

    def newest_state(self):
        """(keyframe, Pose3, velocity, ConstantBias) of the newest keyframe."""
        kf = self.window[-1]
        return (kf, self.values.atPose3(X(kf.id)), np.asarray(self.values.atVector(V(kf.id)), float),
                self.values.atConstantBias(B(kf.id)))

    def newest_pose(self) -> gtsam.Pose3:
        return self.values.atPose3(X(self.window[-1].id))

    # ------------------------------------------------------------------ initialisation
    def initialise(self, kf: Keyframe, R_wb: np.ndarray, p_wb: np.ndarray, v_w: np.ndarray,
                   bg: np.ndarray, ba: np.ndarray, moving: bool,
                   velocity_sigma: float | None = None):
        ic = self.cfg["init"]
        # the start window (window_size) after a motion start only: a static start knows
        # its velocity (zero) and so its scale from the first IMU samples
        self.start.begin(kf.t_state, moving)
        pose = gtsam.Pose3(gtsam.Rot3(R_wb), np.asarray(p_wb, float))
        bias = gtsam.imuBias.ConstantBias(np.asarray(ba, float), np.asarray(bg, float))
        self._insert_kf(kf, pose, np.asarray(v_w, float), bias)
        # gauge: position and yaw fixed; roll/pitch from gravity (static) or alignment
        rp = GAUGE_SIGMA_ROLL_PITCH_MOTION if moving else GAUGE_SIGMA_ROLL_PITCH_STATIC
        pose_sig = np.r_[rp, rp, [GAUGE_SIGMA_POS_YAW] * 4]
        self.factors.add(gtsam.PriorFactorPose3(X(kf.id), pose, gtsam.noiseModel.Diagonal.Sigmas(pose_sig)), {kf.id}, "init")
        vs = (ic["velocity_sigma"] * (MOTION_VELOCITY_SIGMA_FACTOR if moving else 1)
              if velocity_sigma is None else velocity_sigma)
        self.factors.add(gtsam.PriorFactorVector(V(kf.id), np.asarray(v_w, float), gtsam.noiseModel.Isotropic.Sigma(3, vs)), {kf.id}, "init")
        bsig = np.r_[[ic["bias_accel_sigma"]] * 3, [ic["bias_gyro_sigma"]] * 3]
        self.factors.add(gtsam.PriorFactorConstantBias(B(kf.id), bias, gtsam.noiseModel.Diagonal.Sigmas(bsig)), {kf.id}, "init")
        self.factors.add(gtsam.PriorFactorVector(T(0), self.theta(), gtsam.noiseModel.Diagonal.Sigmas(self.tm.prior_sigmas())), set(), "theta_prior")
        if self.ext:
            mc = self.cfg["models"]
            es = np.r_[[np.deg2rad(mc["extrinsics_prior_sigma_deg"])] * 3, [mc["extrinsics_prior_sigma_cm"] * 0.01] * 3]
            self.factors.add(gtsam.PriorFactorPose3(C(0), self.T_bc0, gtsam.noiseModel.Diagonal.Sigmas(es)), set(), "ext_prior")
        self._attach_observations(kf)

    def restart(self, td_s: float):
        """Forget the window, its prior and its landmarks (the estimate failed, see
        vio.health) and start from td_s, ready for initialise(). What the run has produced
        stays: finished poses, counters, stage times, residual records, clock steps. The
        keyframes still in the window are not written (they are the failed estimate)."""
        self._write_dropped({}, bend=False)   # the frames before the last finished keyframe
        keep = {k: getattr(self, k) for k in ("counters", "times", "finished_poses", "residual_log",
                                             "residual_sink", "next_id")}
        steps = self.clock.steps
        theta = self.theta()
        self.__init__(*self._init_args)
        for k, v in keep.items():
            setattr(self, k, v)
        self.clock.steps = steps
        self.set_td(td_s, theta)

    def set_td(self, td_s: float, theta: np.ndarray | None = None):
        """Start from another td (before initialise: the initialisation found a better
        starting value than td_init)."""
        theta = self.theta() if theta is None else theta
        theta[0] = float(td_s)
        self.values.update(T(0), theta)
        self.tm.last_good_td = float(td_s)

    def seed_landmarks(self, points: dict):
        """World points of tracks known before the window (from the initialisation)."""
        self.lmk.seed(points, self.window)

    def retract_steps_since(self, t_bad: float, t_fail: float, why: str):
        self.clock.retract_since(t_bad, t_fail, why)

    def _insert_kf(self, kf, pose, vel, bias):
        self.values.insert(X(kf.id), pose)
        self.values.insert(V(kf.id), vel)
        self.values.insert(B(kf.id), bias)
        self.window.append(kf)

    def make_keyframe(self, t_cam, exposure_s, track_ids, xy, vel, row_c) -> Keyframe:
        coeff = self.tm.coeff(t_cam, exposure_s)
        s = float(coeff @ self.theta())
        kf = Keyframe(self.next_id, t_cam, coeff, s, np.asarray(track_ids, np.int64), np.asarray(xy, float),
                      np.asarray(vel, float), np.asarray(row_c, float), -np.ones(len(track_ids), np.int64))
        self.next_id += 1
        return kf

    # ------------------------------------------------------------------ adding frames
    def add_keyframe(self, kf: Keyframe, static: bool):
        t0 = time.perf_counter()
        prev = self.window[-1]
        f, pim = self.imu_term.factor(self.values, prev, kf)
        prev_pose = self.values.atPose3(X(prev.id))
        state = gtsam.NavState(prev_pose, self.values.atVector(V(prev.id)))
        bias = self.values.atConstantBias(B(prev.id))
        pred = pim.predict(state, bias)
        kf.static = static
        self._insert_kf(kf, pred.pose(), pred.velocity(), bias)
        self.factors.add(f, {prev.id, kf.id}, "imu")
        if static:
            self.counters.static_intervals += 1
        others = self.window[:-1]
        for fs, kids, tag in self.still.factors(kf.id, prev.id, static, {k.id for k in others},
                                                [k.id for k in others if k.static], prev_pose):
            self.factors.add(fs, kids, tag)
        if static:
            # the anchor keyframe stays (select_keyframe would drop it with its factors)
            for k in self.window:
                if k.id == self.still.anchor and k.is_keyframe is None:
                    k.is_keyframe = True
        # td random walk between frames, applied to the prior's td entry (covariance form)
        dt = kf.t_cam - prev.t_cam
        if self.prior is not None and self.td_mode == "online" and dt > 0:
            self.prior.inflate_td(self.tm.rw_var_per_s * dt)
        self.times.preintegration += time.perf_counter() - t0
        t1 = time.perf_counter()
        self._attach_observations(kf)
        self.times.bookkeeping += time.perf_counter() - t1

    def _attach_observations(self, kf: Keyframe):
        self.lmk.attach(kf)
        # image velocity from the neighbouring frames, never from the observation itself
        # (only needed when the td Jacobian uses measured velocities)
        if self.cfg["vision"]["velocity"] == "measured":
            measured_image_velocities(self.window)

    # ------------------------------------------------------------------ keyframe selection
    def select_keyframe(self):
        """Decide whether the second-newest frame stays a keyframe (vio.estimator.keyframes);
        drop it if not."""
        kc = self.cfg["window"]
        if len(self.window) < 3 or float(kc["kf_parallax_px"]) <= 0:
            for kf in self.window[:-1]:
                kf.is_keyframe = True if kf.is_keyframe is None else kf.is_keyframe
            return
        a, b, c = self.window[-3], self.window[-2], self.window[-1]
        if b.is_keyframe is not None:
            return
        if keep_as_keyframe(a, b, self._kf_policy(), self.focal, self.start.min_interval_s(len(self.window), b.t_state)):
            b.is_keyframe = True
            return
        self._drop(b, a, c)

    def _sats_on(self, t_newest: float) -> bool:
        """Whether a frame dropped now becomes a satellite (the gates of _drop)."""
        return self.use_sats and self.satgate.on and self.start.settled(t_newest)

    def _kf_policy(self) -> dict:
        """The keyframe policy's settings now: while dropped frames become satellites their
        observations stay, so keyframes may be window.satellites_kf_factor further apart
        (the window spans more time at the same number of states). Not for the frames
        within window.start_span_s before a clock step's onset (those a rollback replays:
        dropped at 3x the spacing, they were written up to 0.085 m off on a 3.4 m/s slalom,
        0.027 m at 1x; 1x on both sides of the onset: that run's ATE 1.7x its clean run's,
        1.4x with this)."""
        kc = self.cfg["window"]
        k = float(kc["satellites_kf_factor"])
        t = self.window[-1].t_state
        if k == 1.0 or not self._sats_on(t) or any(
                -float(kc["start_span_s"]) < t - float(st["onset_t_cam_s"]) < 0.0 for st in self.clock.steps):
            return kc
        return {**kc, "kf_parallax_px": k * float(kc["kf_parallax_px"]),
                "kf_max_interval_s": k * float(kc["kf_max_interval_s"])}

    def _will_be_dropped(self) -> bool:
        """Whether select_keyframe will drop the newest frame when the next one arrives."""
        kc = self.cfg["window"]
        if len(self.window) < 2 or float(kc["kf_parallax_px"]) <= 0 or self.window[-1].is_keyframe:
            return False
        return not keep_as_keyframe(self.window[-2], self.window[-1], self._kf_policy(), self.focal,
                                    self.start.min_interval_s(len(self.window) + 1, self.window[-1].t_state))

    def _drop(self, b: Keyframe, a: Keyframe, c: Keyframe):
        self.counters.frames_dropped_not_keyframe += 1
        Pa = self.values.atPose3(X(a.id))
        sat = self._rehang_and_make(b, a, c, self._sats_on(c.t_state))
        rel = Pa.between(self.values.atPose3(X(b.id)))
        rel_c = Pa.between(self.values.atPose3(X(c.id)))
        frac = (b.t_cam - a.t_cam) / max(c.t_cam - a.t_cam, 1e-9)
        self._dropped_rel.setdefault(a.id, []).append(DroppedFrame(b.t_cam, b.coeff, rel, rel_c, c.id, frac, b.id))
        self.factors.drop_touching(b.id)
        if self.prior is not None and X(b.id) in self.prior.keys:
            self.prior.marginalise([X(b.id), V(b.id), B(b.id)])
        for key in (X(b.id), V(b.id), B(b.id)):
            self.values.erase(key)
        self.window.remove(b)
        self.factors.add(self.imu_term.factor(self.values, a, c)[0], {a.id, c.id}, "imu")
        if sat:
            # its observations stay (a satellite's): chunks that started there start at a
            self.lmk.frame_to_satellite(b, a)
            return
        # its observations are dropped; chunks that started there start at c (or end)
        self.lmk.frame_dropped(self.window, b, c)

    def _rehang_and_make(self, b: Keyframe, a: Keyframe, c: Keyframe, make: bool) -> bool:
        """b (dropped, between keyframe a and the newest frame c) becomes a satellite of a
        and c if `make`, and the satellites that hung on b hang on c from now on. Not across
        an IMU gap (the satellite's pose is the IMU's): those leave the window with their
        observations. Returns whether b became one."""
        hung = [st for st in self.sats if st.c == b.id]
        if not make and not hung:
            return False
        if self.imu_term.imu.gap_within(a.t_state, c.t_state) > 0:
            for st in hung:
                self._remove_satellite(st)
            return False
        bias = self.values.atConstantBias(B(a.id))
        pim_ac = self.imu_term.imu.preintegrate(self.imu_term.params, bias, a.t_state, c.t_state)
        for st in hung:
            # only its a -> c changed: its a -> b is kept (at the bias it was integrated at,
            # corrected to a's bias now to first order, as _refresh_satellites does)
            st.c, st.pim_ac = c.id, pim_ac
            st.refresh(bias)
        self._sat_version += 1
        if make:
            pim_ab = self.imu_term.imu.preintegrate(self.imu_term.params, bias, a.t_state, b.t_state)
            self.sats.append(Satellite.make(b, a.id, c.id, pim_ab, pim_ac, self.imu_term.gravity, bias))
            self.counters.satellites += 1
        return make

    def _remove_satellite(self, st: Satellite):
        self.sats.remove(st)
        self._sat_version += 1
        self.lmk.frame_removed(self._frame_list(), st.kf)

    def _refresh_satellites(self, recut: bool = False):
        """The satellites' IMU terms at their keyframe's bias now (when it moved by more than
        SAT_BIAS_REFRESH), or re-preintegrated at their new instants (a re-cut)."""
        if not self.sats:
            return
        slot = {kf.id: kf for kf in self.window}
        changed = False
        for st in self.sats:
            a = slot[st.a]
            bias = self.values.atConstantBias(B(a.id))
            if recut:
                st.pim_ab = self.imu_term.imu.preintegrate(self.imu_term.params, bias, a.t_state, st.kf.t_state)
                st.pim_ac = self.imu_term.imu.preintegrate(self.imu_term.params, bias, a.t_state, slot[st.c].t_state)
            else:
                d = bias.vector() - st.bias_at          # [accel 3, gyro 3]
                if np.abs(d[3:]).max() <= SAT_BIAS_REFRESH[1] and np.abs(d[:3]).max() <= SAT_BIAS_REFRESH[0]:
                    continue
            st.refresh(bias)
            changed = True
        if changed:
            self._sat_version += 1

    # ------------------------------------------------------------------ observations
    def _layout_frames(self):
        """The satellites' Layout (vio.estimator.satellites), cached until the window or a
        satellite changes."""
        # (object ids: a restored snapshot's frames are other objects with the same ids)
        key = (tuple(id(kf) for kf in self.window), tuple(id(s) for s in self.sats), self._sat_version)
        if self._lay is None or self._lay[0] != key:
            self._lay = (key, sat_layout(self.window, self.sats, bool(self.cfg["window"]["satellites_imu_noise"])))
        return self._lay[1]

    def _frame_list(self) -> list:
        """The observing frames in time order (the window without satellites)."""
        return self._layout_frames().frames if self.sats else self.window

    def _frames(self, values=None):
        """(the observing frames in time order, their FrameMap onto the window slots): the
        keyframes and the satellites; (the window, None) without satellites."""
        if not self.sats:
            return self.window, None
        lay = self._layout_frames()
        Rs, _ = win.pose_arrays(self.values if values is None else values, self.window)
        return lay.frames, frame_map(lay, Rs)

    def _frame_poses(self, values, states=None):
        """(R, p) of the observing frames' body poses at values (pose_arrays of the window
        when there are no satellites); states: _slot_states(values), when already read."""
        if not self.sats:
            return win.pose_arrays(values, self.window) if states is None else states[:2]
        Rs, ps, bias = self._slot_states(values) if states is None else states
        return frame_poses(self._layout_frames(), Rs, ps, bias)

    def _slot_states(self, values):
        """(R (nW,3,3), p (nW,3), bias (nW,6) in gtsam order [accel, gyro]) of the window slots."""
        Rs, ps = win.pose_arrays(values, self.window)
        return Rs, ps, np.array([values.atConstantBias(B(kf.id)).vector() for kf in self.window]).reshape(-1, 6)

    def _vision_rows(self) -> np.ndarray:
        """The layout rows of the vision system's dims: the slots' poses, with satellites
        also the slots' biases (their poses are the IMU's), then the global dims."""
        return win.vision_rows(len(self.window), self.n_glob, bias=bool(self.sats))

    def _camera_poses(self):
        Tbc = self.T_bc()
        Rs, ps = self._frame_poses(self.values)
        Rbc = Tbc.rotation().matrix()
        return Rs @ Rbc, ps + Rs @ Tbc.translation()

    def _build_obs(self, need_landmarks=None):
        """The window's observations (VisionTerm.build). need_landmarks(uniq) -> mask over
        the chunks uniq: only their observations get predicted image velocities, the others'
        are NaN (the marginalisation uses those of the chunks it consumes or keeps alone: the
        prediction for every observation was half of its build, ~1 ms a keyframe)."""
        if need_landmarks is None or self.vision.vc["velocity"] != "predicted":
            return self.vision.build(self._frame_list(), self.lmk, self._predicted_velocity)
        ob = self.vision.build(self._frame_list(), self.lmk, None)
        rows = need_landmarks(ob["uniq"])[ob["lm"]]
        v = np.full_like(ob["v"], np.nan)
        if rows.any():
            # (per observation: the same values as predicting all of them)
            v[rows] = self._predicted_velocity(ob["w"][rows], self.lmk.P[ob["uniq"]][ob["lm"][rows]])
        ob["v"] = v
        return ob

    def _layout(self):
        return win.layout(self.window, self.tm.n, self.ext, self.kept)

    def _kept_rows(self, ob, off):
        """(which of ob's landmarks are kept ones, their rows (K, 3) in the layout off)."""
        keys = self.lmk.kept_key[ob["uniq"]]
        km = keys >= 0
        lrows = np.array([np.arange(off[L(int(k))][0], off[L(int(k))][0] + 3) for k in keys[km]],
                         np.int64).reshape(-1, 3)
        return km, lrows

    def _predicted_velocity(self, ws, P_w):
        frames = self._frame_list()
        states = self._slot_states(self.values)         # the window's states, read once
        Rs, ps = self._frame_poses(self.values, states)
        Rk, bg = states[0], states[2][:, 3:]
        vk = np.array([np.asarray(self.values.atVector(V(kf.id))) for kf in self.window]).reshape(-1, 3)
        if self.sats:
            # a satellite's velocity is the IMU's from its keyframe a (Satellite.velocity), its
            # rate at a's bias
            lay = self._layout_frames()
            parent = np.where(lay.kslot >= 0, lay.kslot, lay.pa[np.maximum(lay.si, 0)])
            pa = np.asarray(lay.pa, np.int64)
            vs = sat_velocities(self.sats, Rk[pa], vk[pa])
            vw = np.where((lay.kslot >= 0)[:, None], vk[np.maximum(lay.kslot, 0)], vs[np.maximum(lay.si, 0)] if vs.size else 0.0)
        else:
            parent = np.arange(len(frames))
            vw = vk
        G, have = self._frame_gyro_means(frames)
        om = np.where(have[:, None], G - bg[parent], 0.0)
        return predicted_image_velocity(ws, P_w, Rs, ps, vw, om, self.T_bc())

    def _frame_gyro_means(self, frames):
        """(the raw gyro means at the frames' instants (nF, 3), which exist): kept until the
        frames or their instants change (a Python loop over ~50 frames at every build)."""
        key = tuple(kf.t_state for kf in frames)
        if self._gyro_means is None or self._gyro_means[0] != key:
            means = [self.imu_term.gyro_mean(t) for t in key]
            have = np.array([m is not None for m in means], bool)
            G = np.array([np.zeros(3) if m is None else m for m in means], float).reshape(-1, 3)
            self._gyro_means = (key, G, have)
        return self._gyro_means[1], self._gyro_means[2]

    def _vision(self, ob, values, P, want_jac=True, mask_lm=None, theta_free=True, n_glob=None,
                mask_obs=None, jac_at=None):
        """The vision term at (values, P); jac_at = (values, P) of its Jacobians (_jac_at).
        With satellites the blocks are mapped onto the window slots at the point the
        Jacobians are taken (the map only then: a cost alone needs none, and a cost is
        asked for at every Levenberg-Marquardt try)."""
        Rs, ps = self._frame_poses(values)
        Tbc = values.atPose3(C(0)) if self.ext else self.T_bc0
        proj = None
        if jac_at is not None and want_jac:
            jv, jP = jac_at
            _, proj = self._frames(jv)
            jac_at = (*self._frame_poses(jv), jv.atPose3(C(0)) if self.ext else self.T_bc0, jP)
        else:
            if want_jac:
                _, proj = self._frames(values)
            jac_at = None
        return self.vision.linearise(ob, Rs, ps, Tbc, np.asarray(values.atVector(T(0)), float), P,
                                     self.n_glob if n_glob is None else n_glob, want_jac=want_jac,
                                     mask_lm=mask_lm, theta_free=theta_free, mask_obs=mask_obs,
                                     jac_at=jac_at, proj=proj)

    def _jac_at(self, values, P, ob):
        """Where the Jacobians are taken: with first-estimate Jacobians (window.fej), every
        variable of the prior at the prior's linearisation point (its first estimate), the
        others (the newest keyframes, the landmarks not kept) at values; else None (at
        values). Why: the prior's information was computed with Jacobians at that point; a
        factor on the same variable linearised elsewhere breaks the unobservable directions
        (global position and yaw) that the two share, and the window gains yaw information
        that no measurement gave (OpenVINS, Huang et al. 2010; DSO does the same in a
        window). Returns (values, P) or None."""
        if not self.fej or self.prior is None:
            return None
        jv = gtsam.Values(values)
        lin = self.prior.lin
        for key in self.prior.keys:
            if jv.exists(key):
                jv.update(key, win.value_of(lin, key))
        jP = P
        if self.kept and ob["uniq"].size:
            keys = self.lmk.kept_key[ob["uniq"]]
            at = [i for i in np.nonzero(keys >= 0)[0] if L(int(keys[i])) in self.prior.keys]
            if at:
                jP = P.copy()
                for i in at:
                    jP[i] = lin.atVector(L(int(keys[i])))
        return jv, jP

    def _whitened_errors(self, ob, P):
        Rs, ps = self._frame_poses(self.values)
        return self.vision.whitened_errors(ob, Rs, ps, self.T_bc(), self.theta(), P)

    def _drop_observations(self, ob, bad):
        self.lmk.drop_observations(self._frame_list(), ob, bad)

    # ------------------------------------------------------------------ the prior
    def _prior_system(self, values, off, N, drop_theta=False, memo=None):
        if self.prior is None:
            return np.zeros((N, N)), np.zeros(N), 0.0
        dx = None if drop_theta else self._prior_dx(values, memo)
        return self.prior.system(values, off, N, self.tm.n, drop_theta=drop_theta, dx=dx)

    def _prior_cost(self, values, memo=None):
        return 0.0 if self.prior is None else self.prior.cost(values, self._prior_dx(values, memo))

    def _prior_dx(self, values, memo):
        """The prior's dx at values, computed once per values object within one solve (memo:
        {id: (values, dx)}; the solve's values are never changed in place, and holding them
        keeps their ids from being reused): a try's cost and the next linearisation are at
        the same values."""
        if memo is None:
            return self.prior.dx(values)
        hit = memo.get(id(values))
        if hit is None or hit[0] is not values:
            hit = memo[id(values)] = (values, self.prior.dx(values))
        return hit[1]

    def _prior_theta_cov(self):
        cov = None if self.prior is None else self.prior.theta_cov(self.tm.n)
        if cov is None:
            s = self.cfg["td"]["prior_sigma_ms"] * 1e-3
            return np.eye(self.tm.n) * s * s
        return cov

    # ------------------------------------------------------------------ optimisation
    def _imu_motion(self, values):
        """The IMU's departure from constant velocity over the window (ImuTerm.
        motion_excitation), at the newest keyframe's bias: the gate's second condition."""
        a, b = self.window[0], self.window[-1]
        return self.imu_term.motion_excitation(a.t_state, b.t_state, values.atConstantBias(B(b.id)))

    def _presolve_gate(self, ob, P):
        """Reject what cannot be right before the solve (VisionTerm.presolve_rejects)."""
        bad, near = self.vision.presolve_rejects(ob, *self._whitened_errors(ob, P))
        if not bad.any():
            return ob, P
        self.counters.obs_rejected_depth += int(near.sum())
        self.counters.obs_rejected_chi2 += int((bad & ~near).sum())
        self._drop_observations(ob, bad)
        # the rest, less the chunks that went back to pending (build() again, the same)
        ob = VisionTerm.subset(ob, ~bad & (self.lmk.state[ob["cid"]] == ACTIVE))
        return ob, self.lmk.P[ob["uniq"]].copy()

    def optimise(self) -> StepResult:
        t0 = time.perf_counter()
        prop = self._propagated() if self._may_propagate() else None
        self._newest_unsolved = prop is not None
        if prop is not None:
            self.counters.frames_propagated += 1
            self.times.linearise_optimise += time.perf_counter() - t0
            return prop
        self._refresh_satellites()
        self.lmk.triangulate_pending(self._frame_list(), *self._camera_poses(), self.vision.sigma_n,
                                     self.vision.residual_scale, self.counters)
        ob = self._build_obs()
        P = self.lmk.P[ob["uniq"]].copy()
        if ob["w"].size:
            ob, P = self._presolve_gate(ob, P)
        off, N = self._layout()
        vidx = self._vision_rows()
        th0 = STATE_DIM * len(self.window)
        free = np.ones(N, bool)
        gate = {"status": "fixed" if self.td_mode != "online" else None, "excitation": 0.0}
        if self._step_next and self.td_mode == "online":
            gate["status"] = "step"      # the first solve after a step applied at its onset
        self._step_next = False
        km, lrows = self._kept_rows(ob, off)
        kept_at = np.nonzero(km)[0]
        kept_keys = [L(int(k)) for k in self.lmk.kept_key[ob["uniq"][kept_at]]]
        dx_memo: dict = {}

        def linearise(x, it, final):
            values, P = x
            ja = self._jac_at(values, P, ob)
            cost_v, vis = self._vision(ob, values, P, theta_free=True, jac_at=ja)
            vis, kept_blocks = VisionTerm.split_kept(vis, km)
            Hf, gf, cost_f, Hth = self.factors.system(values, off, N, split_tag="theta_prior",
                                                      jac_at=None if ja is None else ja[0])
            Hp, gp, cost_p = self._prior_system(values, off, N, memo=dx_memo)
            # the non-vision part (H_nonvis) holds the kept landmarks' vision too: they are
            # dense variables, not eliminated; the clock-step test gets it without them
            Hn, gn = Hf + Hp, gf + gp
            Hfp, gfp = (Hn.copy(), gn.copy()) if kept_at.size else (Hn, gn)
            VisionTerm.add_kept(Hn, gn, kept_blocks, vidx, lrows)
            cost_all = cost_v + cost_f + cost_p

            def reduced():
                """The undamped landmark-reduced system (H, g) and its vision part Hv; the
                complement the clock-step test reuses goes into vis."""
                Hv, gv, Hinv, C_ = VisionTerm.eliminate_landmarks(vis, want_c=True)
                if not kept_at.size:
                    # every landmark eliminated: the clock-step test reuses this complement
                    # (before the satellites' nuisance is eliminated: the test's extra column
                    # meets it too)
                    vis["schur"] = (*vis.get("full", (Hv, gv)), C_, Hinv)
                H = Hn.copy()
                g = gn.copy()
                H[np.ix_(vidx, vidx)] += Hv
                g[vidx] += gv
                return H, g, Hv

            if it > 0 and not final:
                # between the first (the gate's) and the last, the undamped reduction only when
                # asked for (the last linearisation's covariances and clock-step test): a step
                # needs only its diagonal
                dv = VisionTerm.reduced_diagonal(vis)
                if dv is not None:
                    diag = Hn.diagonal().copy()
                    diag[vidx] += dv
                    return Linearised(None, None, vis, Hn, gn, cost_all, cost_v, Hfp, gfp,
                                      finish=lambda: reduced()[:2], diag=diag)
            H, g, Hv = reduced()
            if it == 0:
                # the gate: the window's own td information, the prior's td taken out
                Hw = (Hf - Hth) + self._prior_system(values, off, N, drop_theta=True)[0]
                VisionTerm.add_kept(Hw, np.zeros(N), kept_blocks, vidx, lrows)
                Hw[np.ix_(vidx, vidx)] += Hv
                sigma_win = window_td_sigma(Hw, th0, self.tm.n)
                gate["excitation"] = self.tm.excitation(sigma_win)
                if gate["status"] is None:
                    gate["status"] = self.tm.gate(sigma_win, self._imu_motion(values))
                    self.counters.td_held_constant_velocity += int(self.tm.held_by_imu)
                if gate["status"] not in ("estimating", "step"):
                    free[th0:th0 + self.tm.n] = False
            return Linearised(H, g, vis, Hn, gn, cost_all, cost_v, Hfp, gfp)

        def cost(x):
            values, P = x
            return (self._vision(ob, values, P, want_jac=False)[0] + self.factors.cost(values)
                    + self._prior_cost(values, dx_memo))

        def retract(x, dx, dP):
            vals = x[0].retract(win.to_vector_values(dx, off))
            P = x[1].copy()
            P[~km] += dP
            for i, key in zip(kept_at, kept_keys):     # kept points: their step is in dx
                P[i] = vals.atVector(key)
            return vals, P

        td_start = float(self.theta()[0])
        wc = self.cfg["window"]

        # a newest frame that the next frame will drop as no keyframe (the decision is a
        # function of it and the keyframe before it, known now) gets fewer iterations: its
        # observations leave with it, only its pose relative to that keyframe stays
        passing = self._will_be_dropped()

        def max_iterations(x):
            # while td is still moving (convergence, re-cuts) the window gets more iterations
            moving = abs(float(np.asarray(x[0].atVector(T(0)))[0]) - td_start) > self.tm.settled
            if moving:
                return int(wc["max_iterations_td_moving"])
            # (0 for a passing frame: not solved when it can be propagated; one iteration else)
            return max(1, int(wc["max_iterations_not_keyframe"] if passing else wc["max_iterations"]))

        (values, P), self.lam, last, n_it, n_refused = levenberg_marquardt(
            (self.values, P), linearise, cost, retract, free, self.lam, max_iterations, vidx, N,
            float(wc["landmark_damping_floor"]))
        last.form()          # the undamped reduction: the covariances, the clock-step test's complement
        self.counters.lm_iterations += n_it
        self._td_settled = abs(float(np.asarray(values.atVector(T(0)))[0]) - td_start) <= self.tm.settled
        self.counters.lm_tries_refused += n_refused
        self.values = values
        status = gate["status"]
        self.lmk.P[ob["uniq"]] = P
        # kept points the window no longer sees moved with the prior (one scan of the table)
        for c in np.nonzero(self.lmk.kept_key[: self.lmk.n] >= 0)[0] if self.kept else ():
            self.lmk.P[c] = values.atVector(L(int(self.lmk.kept_key[c])))
        e2, depth = self._whitened_errors(ob, P)     # once, for the step test and the gate
        if status == "estimating" and self.cfg["td"]["detect_steps"]:
            keep = self.vision.frame_inliers(ob, e2)
            if self._clock_step(keep, last.vis, (last.H_factors, last.g_factors)):
                status = "step"
        bad = self.vision.outliers(e2, depth)
        if bad.any():
            self.counters.obs_rejected_chi2 += int(bad.sum())
            self._drop_observations(ob, bad)
        self.times.linearise_optimise += time.perf_counter() - t0
        return self._report(last, free, th0, status, gate["excitation"], ob)

    # ------------------------------------------------------------------ propagated frames
    def _may_propagate(self) -> bool:
        """A newest frame the next one will drop as no keyframe is not solved when
        window.max_iterations_not_keyframe is 0: its observations leave the window with it and
        only its pose relative to the keyframe before it stays (written with that keyframe),
        so solving the window with them only moves the other states by information that is
        then thrown away. It is the IMU prediction from that keyframe's solved state instead.
        Not after a clock step (its first solve frees td), nor while td still moves (the
        last solve moved it by more than td.settled_threshold_ms) or is known to less than
        PROPAGATE_MAX_TD_SIGMA_S (measured on real V1_01 with the camera 30 ms late: with
        either guard alone, td swung between -18 and -37 ms after the motion onset and the
        run diverged, ATE 2.6 m), and only from a keyframe whose joint
        covariance the last solve left, linked to it by the IMU factor alone."""
        if int(self.cfg["window"]["max_iterations_not_keyframe"]) > 0 or self._step_next:
            return False
        if self._last_result is None or self._newest_cov is None or len(self.window) < 2:
            return False
        if not self._td_settled or (self._last_result.status != "fixed"
                                    and not self._last_result.sigma < PROPAGATE_MAX_TD_SIGMA_S):
            return False
        a, b = self.window[-2], self.window[-1]
        if self._newest_cov[0] != a.id or b.static or not self._will_be_dropped():
            return False
        on_b = [(t, k) for _, k, t in self.factors.items if b.id in k]
        return on_b == [("imu", {a.id, b.id})]

    def _propagated(self) -> StepResult | None:
        """The result of a frame that is not solved (_may_propagate): its state is the IMU
        prediction from the keyframe a before it (add_keyframe put it in the values), its pose
        covariance a's joint covariance [pose, velocity, bias] carried through the IMU factor
        a -> b: the marginal of b in the information of a's Gaussian plus that factor - what
        a solve without b's observations gives (b's time shift, sigma_td x speed ~0.1 mm, is
        left out). td and its sigma are the last solve's (the random walk since added); None
        when the propagation cannot be factored (the frame is solved then)."""
        a, b = self.window[-2], self.window[-1]
        # the IMU factor's normal equations over [a, b] ([pose, velocity, bias] each, the
        # window layout's tangent: GTSAM's own Jacobians, no hand-written propagation)
        off, n = win.layout([a, b], 0, False)
        sel = [t == "imu" and k == {a.id, b.id} for _, k, t in self.factors.items]
        Lam = self.factors.system(self.values, off, n, sel=sel)[0]
        try:
            Lam[:STATE_DIM, :STATE_DIM] += np.linalg.inv(self._newest_cov[1])
        except np.linalg.LinAlgError:
            return None
        Sb = marginal_cov(Lam, np.ones(2 * STATE_DIM, bool), range(STATE_DIM, 2 * STATE_DIM))
        if Sb is None or not np.all(np.isfinite(Sb)):
            return None
        last = self._last_result
        th = self.theta()
        sig = np.array(last.theta_sigma, float).copy()
        if last.status != "fixed" and sig.size:
            sig[0] = np.sqrt(sig[0] ** 2 + self.tm.rw_var_per_s * max(b.t_cam - a.t_cam, 0.0))
        self.tm.record(b.t_cam, th, 4 * self.W)
        res = StepResult(b.t_state, float(th[0]), float(sig[0]), float(last.excitation), last.status, th, sig,
                         pose_cov=0.5 * (Sb[:6, :6] + Sb[:6, :6].T), pose=self.newest_pose().matrix(),
                         vision_rms=last.vision_rms)
        return res

    def _report(self, last, free, th0, status, excitation, ob) -> StepResult:
        """Marginal covariances of the newest pose (GTSAM tangent [rot, trans], body frame)
        and, when estimating, of the time parameters (when held they come from the prior
        alone); the extrinsic's sigma when it is a state; the start window's velocity test."""
        th = self.theta()
        est_theta = status in ("estimating", "step")
        m = newest_marginals(last.H, free, th0, self.tm.n, self.ext, est_theta, self.start.open)
        pose_cov = m["pose"]
        self._newest_cov = None if m["state"] is None else (self.window[-1].id, m["state"])
        if m["ext"] is not None:
            self.ext_sigma = np.sqrt(np.clip(np.diag(m["ext"]), 0, None))
        if m["vel"] is not None:
            self.start.maybe_end(np.asarray(self.values.atVector(V(self.window[-1].id)), float),
                                 m["vel"], self.window[-1].t_state)
        if est_theta and m["theta"] is not None:
            Sig = m["theta"]
            self.tm.last_good_td = float(th[0])
        else:
            Sig = self._prior_theta_cov()
        sig = np.sqrt(np.clip(np.diag(Sig), 0, None))
        if status == "fixed":
            sig[0] = 0.0
        self.status = status
        self.tdwin.update(status, float(sig[0]))
        self.satgate.update(status, float(sig[0]))
        self.counters.frames_td_window += int(self.tdwin.size(self.W) > self.W)
        self.tm.record(self.window[-1].t_cam, th, 4 * self.W)
        self._maybe_recut()
        n_obs = int(ob["w"].size)
        v_rms = float(np.sqrt(2.0 * last.cost_vision / n_obs)) if n_obs and last is not None else float("nan")
        self._last_result = StepResult(self.window[-1].t_state, float(th[0]), float(sig[0]), float(excitation),
                                       status, th, sig, pose_cov=pose_cov, pose=self.newest_pose().matrix(),
                                       vision_rms=v_rms)
        return self._last_result

    # ------------------------------------------------------------------ clock steps
    def _clock_step(self, keep, vis, nonvis) -> bool:
        """Run the clock-step test (vio.estimator.timemodel.ClockSteps); on a step, the frames
        before its onset keep the offset from before the step's first frames entered, and td
        is re-opened in the prior. With rollback_steps the step is only reported
        (found_step): the caller restores a state from before its onset and applies it there
        (apply_step), because by the time a step is found the frames after it have already
        bent the window - measured on a 3.4 m/s slalom: the pre-step keyframes stretched by
        0.10 m over 1.2 s, written so, 1.7 s of poses 0.14 m off (ATE 2.3x the clean run)."""
        off, N = self._layout()
        vidx = self._vision_rows()
        # the vision of the frame inliers (keep) with one more global dim: the newest frames'
        # own td change (every landmark eliminated, kept ones too: nonvis holds only their
        # prior information)
        vision = lambda newest: VisionTerm.split_column_eliminated(vis, keep, newest, self.tm.n)  # noqa: E731
        found = self.clock.detect(lambda k: split_td(vision, k, nonvis, len(self.window), N, vidx, self.tm.n,
                                                     self.n_glob),
                                  self.window, self.W)
        if found is None:
            return False
        onset, step = found
        if self.rollback_steps:
            self.found_step = (onset, step)
            self.clock.steps.remove(step)    # recorded when applied (apply_step)
            return False
        self.apply_step(onset, step, where_found=True)
        return True

    def apply_step(self, onset: float, step: dict, where_found: bool = False):
        """Apply a clock step: the window frames before its onset keep the offset from before
        its first frames entered (the solves since pulled the single td of the straddling
        window: measured -11.5 -> -6.5 ms in the 4 frames before a -40 ms step was declared,
        and freezing them there put the new td 5 ms short), and td is re-opened in the prior.
        Either where it was found, or (the caller's rollback, found_step) on a restored state
        in which no frame of it has entered yet: then every window frame keeps its offset,
        the test waits while the window fills, and the next solve estimates td whatever
        the gate says."""
        if step not in self.clock.steps:
            self.clock.steps.append(step)
        self.counters.clock_steps += 1
        th_pre = self.tm.before(onset, self.theta())
        step["td_before_s"] = float(th_pre[0])
        pending = {} if self._pending_dropped is None else {None: self._pending_dropped[1]}
        freeze_before(self.window + [s.kf for s in self.sats], {**self._dropped_rel, **pending}, onset, th_pre)
        if self.prior is not None:
            self.prior.reopen_td((float(self.cfg["td"]["step_sigma_ms"]) * 1e-3) ** 2,
                                 float(self.theta()[0]))
        if not where_found:
            self.clock.hold(2 * self.W)
            self._step_next = True

    # ------------------------------------------------------------------ rolling back
    # what a frame changes (the rest is configuration, the IMU, or kept across a rollback:
    # the stage times and the residual sink)
    _STATE = ("tm", "clock", "lmk", "still", "start", "tdwin", "satgate", "window", "sats", "kept", "next_id",
              "counters", "status", "ext_sigma", "lam", "_newest_cov", "_last_result", "_newest_unsolved",
              "_td_settled")

    def snapshot(self) -> dict:
        """The estimator's state between two frames, for restore(): a copy that later frames do
        not change (GTSAM factors are immutable here and shared; values, prior, landmarks,
        keyframes and bookkeeping copied)."""
        snap = {k: copy.deepcopy(getattr(self, k)) for k in self._STATE}
        snap["values"] = gtsam.Values(self.values)
        fs = FactorSet()
        fs.items = [(f, set(k), t) for f, k, t in self.factors.items]
        snap["factors"] = fs
        pr = self.prior
        snap["prior"] = None if pr is None else Prior(list(pr.keys), list(pr.dims), pr.H.copy(), pr.g.copy(),
                                                      gtsam.Values(pr.lin))
        snap["_dropped_rel"] = {k: list(v) for k, v in self._dropped_rel.items()}
        pd = self._pending_dropped
        snap["_pending_dropped"] = None if pd is None else (pd[0], list(pd[1]))
        snap["residual_scale"] = self.vision.residual_scale
        return snap

    def restore(self, snap: dict):
        """Back to a snapshot() (used once: its objects become the estimator's)."""
        for k, v in snap.items():
            if k == "residual_scale":
                self.vision.residual_scale = v
            else:
                setattr(self, k, v)
        self.finished_poses = []
        self.found_step = None

    # ------------------------------------------------------------------ re-cutting
    def _maybe_recut(self):
        """Re-cut the window when td moved (vio.estimator.recut)."""
        t0 = time.perf_counter()
        if recut_window(self.window, self.values, self.prior, self.factors, self.imu_term,
                        self.theta(), self.tm.recut):
            self.counters.recuts += 1
            # a satellite's instant moves with its keyframes': its shift and IMU terms too
            for st in self.sats:
                st.kf.s_lin = float(st.kf.coeff @ self.theta())
            self._refresh_satellites(recut=True)
            self.times.preintegration += time.perf_counter() - t0

    # ------------------------------------------------------------------ marginalisation
    def window_size(self) -> int:
        """Keyframes the window keeps now (vio.estimator.keyframes: StartWindow, TdWindow)."""
        return self.tdwin.size(self.start.size(self.window[-1].t_state if self.window else None))

    @property
    def start_window_s(self):
        """How long the last start window lasted (None: none, or still open)."""
        return self.start.lasted_s

    def window_full(self) -> bool:
        # an unsolved newest frame (propagated) leaves with the next frame: the window is not
        # marginalised at a state no solve has seen
        return len(self.window) > self.window_size() + (1 if self._newest_unsolved else 0)

    def marginalise_oldest(self):
        """The exact Schur complement of the linearised factors touching the oldest keyframe
        (its IMU and prior factors, the vision of the chunks it anchors, the global priors)
        becomes the new dense prior on the rest of the window (nothing is thrown away)."""
        t0 = time.perf_counter()
        kf0 = self.window[0]
        holding = self.td_mode == "online" and self.status != "estimating" and self.prior is not None
        var_before = float(self._prior_theta_cov()[0, 0]) if holding else None
        # the observations used here: of the chunks kf0 anchors (consumed, or kept now) and
        # of the kept landmarks
        ob = self._build_obs(lambda u: (self.lmk.first[u] == kf0.id) | (self.lmk.kept_key[u] >= 0))
        self._keep_landmarks(ob, kf0)
        off, N = self._layout()
        vidx = self._vision_rows()
        sel = self.factors.marginal_selection(kf0.id)
        Pall = self.lmk.P[ob["uniq"]]
        ja = self._jac_at(self.values, Pall, ob)
        Hf, gf, _ = self.factors.system(self.values, off, N, sel=sel, jac_at=None if ja is None else ja[0])
        Hp, gp, _ = self._prior_system(self.values, off, N)
        H = Hf + Hp
        g = gf + gp
        # vision: chunks whose first keyframe is kf0 (active ones are consumed, every
        # observation of them), and kf0's own observations of kept landmarks
        if ob["uniq"].size:
            P = self.lmk.P[ob["uniq"]]
            theta_free = self.status == "estimating"
            kept = self.lmk.kept_key[ob["uniq"]] >= 0
            consumed = (self.lmk.first[ob["uniq"]] == kf0.id) & ~kept
            if consumed.any():
                _, vis = self._vision(ob, self.values, P, mask_lm=consumed, theta_free=theta_free,
                                      jac_at=ja)
                keep_l = np.unique(vis["rows"][2])          # the landmarks of those observations
                vis["Hll"], vis["gl"], vis["Bt"] = vis["Hll"][keep_l], vis["gl"][keep_l], vis["Bt"][:, :, keep_l]
                Hv, gv, _ = VisionTerm.eliminate_landmarks(vis)
                H[np.ix_(vidx, vidx)] += Hv
                g[vidx] += gv
                self._record_residuals(ob, P, consumed[ob["lm"]])
                self.lmk.consume(ob["uniq"][consumed], self.counters)
            _, fmap = self._frames()
            first_slot = ob["w"] if fmap is None else fmap.sa[ob["w"]]    # a satellite: its a's
            at0 = (first_slot == 0) & kept[ob["lm"]]
            if at0.any():
                km, lrows = self._kept_rows(ob, off)
                _, vis = self._vision(ob, self.values, P, mask_obs=at0, theta_free=theta_free,
                                      jac_at=ja)
                Hx, gx = VisionTerm.without_nuisance(vis)
                H[np.ix_(vidx, vidx)] += Hx
                g[vidx] += gx
                VisionTerm.add_kept(H, g, VisionTerm.split_kept(vis, km)[1], vidx, lrows)
                self._record_residuals(ob, P, at0)
        # pending chunks anchored at kf0 lose that observation and stay pending
        if ((kf0.chunk >= 0) & (self.lmk.state[kf0.chunk] == PENDING)).any():
            pose0 = self.values.atPose3(X(kf0.id)).compose(self.T_bc())
            R0, c0 = pose0.rotation().matrix(), pose0.translation()
        else:
            R0 = c0 = None
        self.lmk.oldest_leaves(kf0, self.window[1].id, R0, c0, self.counters)
        # kf0's satellites leave with it (their observations of kf0's chunks are in H)
        gone = [s for s in self.sats if s.a == kf0.id]
        if gone:
            frames = self._frame_list()
            Rc, pc = self._camera_poses()
            at = {kf.id: i for i, kf in enumerate(frames)}
            for s in gone:
                i = at[s.kf.id]
                self.lmk.oldest_leaves(s.kf, self.window[1].id, Rc[i], pc[i], self.counters)
            self.sats = [s for s in self.sats if s.a != kf0.id]
        rest = self.window[1:] + [s.kf for s in self.sats]
        self.prior = marginal_prior(H, g, self.window[1:], self.tm.n, self.ext, self.values,
                                    [L(k) for k in self.kept], first=self.prior if self.fej else None)
        self._retire_landmarks(rest)
        if holding:
            # While held, td must not be learnt - not even through its correlation with
            # states that the zero-velocity anchor pins: its variance may only grow.
            var_after = float(self._prior_theta_cov()[0, 0])
            if var_after < var_before:
                self.prior.inflate_td(var_before - var_after)
        self.factors.remove(sel)
        self._finish(kf0)
        for key in (X(kf0.id), V(kf0.id), B(kf0.id)):
            self.values.erase(key)
        self.window.pop(0)
        self.lmk.forget_gone_tracks(self.window + [s.kf for s in self.sats])
        self.times.marginalise += time.perf_counter() - t0

    def _keep_landmarks(self, ob, kf0):
        """Of the chunks kf0 anchors, those whose track the newest frame still sees and whose
        point the window's observations pin (its weakest direction, mostly the depth, to
        window.kept_max_sigma_rel x its distance) become kept landmarks, most observed first,
        up to window.kept_landmarks in all: their points enter the values now and the prior
        at this marginalisation. Why the pinning: the prior is linear in the point, and a
        depth known to a few % is far from linear there - kept anyway, such points biased
        the scale (+0.6 % on a 1.4 m/s slalom, ATE 0.046 -> 0.078 m with 100 kept); pinned
        to 1 % they kept the scale (+0.1 %) but real V1_01 gained less (ATE 41 -> 30 mm
        instead of 20); 2 %: +0.1..0.3 %, V1_01 20-22 mm."""
        room = self.max_kept - len(self.kept)
        if room <= 0 or not ob["uniq"].size:
            return
        u = ob["uniq"]
        newest = self.window[-1].chunk
        cand = ((self.lmk.first[u] == kf0.id) & (self.lmk.kept_key[u] < 0)
                & np.isin(u, newest[newest >= 0]))
        if not cand.any():
            return
        P = self.lmk.P[u]
        _, vis = self._vision(ob, self.values, P, mask_lm=cand)
        sig = np.sqrt(np.linalg.eigvalsh(inv3(vis["Hll"][cand] + LANDMARK_RIDGE * np.eye(3)[None]))[:, -1])
        c0 = self.values.atPose3(X(kf0.id)).compose(self.T_bc()).translation()
        pinned = sig <= self.kept_sigma_rel * np.linalg.norm(P[cand] - c0, axis=1)
        cand[np.nonzero(cand)[0][~pinned]] = False
        n_obs = np.bincount(ob["lm"], minlength=u.size)
        pick = np.nonzero(cand)[0]
        pick = pick[np.argsort(-n_obs[pick], kind="stable")][:room]
        for i in pick:
            c = int(u[i])
            k = self.lmk.keep(c)
            self.values.insert(L(k), self.lmk.P[c].copy())
            self.kept.append(k)
            self.counters.landmarks_kept += 1

    def _retire_landmarks(self, window: list):
        """Kept landmarks no frame of `window` observes leave the prior (marginalised out)."""
        if not self.kept:
            return
        seen = set(np.concatenate([kf.chunk for kf in window]).tolist()) if window else set()
        for k in list(self.kept):
            c = self.lmk.chunk_of_key(k)
            if c in seen:
                continue
            self.prior.marginalise([L(k)])
            self.values.erase(L(k))
            self.kept.remove(k)
            self.lmk.retire(c, self.counters)

    def _record_residuals(self, ob, P, sel):
        """Final residuals of the observations sel of ob leaving the window, for `vio diagnose`."""
        if not sel.any():
            return
        Rs, ps = self._frame_poses(self.values)
        self.residual_sink(self.vision.residual_rows(ob, sel, Rs, ps, self.T_bc(), self.theta(), P))

    def _finish(self, kf: Keyframe):
        """kf's pose is final: write the dropped frames between the keyframe finished before
        it and kf, then kf; kf's own dropped frames wait for the next keyframe's final pose.
        A dropped frame b is its keyframe's pose composed with b's pose relative to it when b
        was dropped, bent by its time fraction of where the frame after b (c, newest then: the
        next keyframe, or the next dropped frame as written) ended against where that solve
        had it (vio.estimator.keyframes.bend_dropped): the window refines both keyframes
        after b left. Why: after a motion start the scale moves by 10-20 % while frames are
        dropped, and a 0.5 s run of dropped frames on a 1.0 m/s slalom ended 0.16 m from the
        keyframe after it (a sawtooth at every keyframe)."""
        P = self.values.atPose3(X(kf.id))
        self._write_dropped({kf.id: P})
        self.finished_poses.append((kf.t_state, P))
        self._pending_dropped = (P, self._dropped_rel.pop(kf.id, []))

    def _write_dropped(self, final: dict, bend: bool = True):
        """Write the pending dropped frames (see _finish); final: keyframe id -> final pose
        (a c not there is taken from the values if it is still in them, else not bent;
        bend False: none is, the window failed)."""
        if self._pending_dropped is None:
            return
        P, entries = self._pending_dropped
        self._pending_dropped = None
        th = self.theta()
        out = {}                     # dropped frame id -> its pose as written
        for d in reversed(entries):  # c, the frame after d, first
            Pc = None
            if bend:
                Pc = out.get(d.c_id, final.get(d.c_id))
                if Pc is None and self.values.exists(X(d.c_id)):
                    Pc = self.values.atPose3(X(d.c_id))
            Pb = P.compose(d.rel)
            out[d.id] = Pb if Pc is None else bend_dropped(Pb, P.compose(d.rel_c), Pc, d.frac)
        for d in entries:
            # its instant with the time parameters as they are now (td may have moved since)
            self.finished_poses.append((d.t_cam + float(d.coeff @ th), out[d.id]))

    def flush(self):
        for kf in self.window:
            self._finish(kf)
        self._write_dropped({})
        self.window = []
        self.sats = []
