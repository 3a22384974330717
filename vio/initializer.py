"""When and from what the estimator starts: the initialisation driver of `vio run`.

vio.init holds the two pure initialisations (static_init, motion_init); this module decides,
frame by frame, which one to try on which data, remembers why each attempt refused, and gives
up with a one-line reason after a configurable span instead of reading a whole sequence.

* Static: at frame f, the IMU over [t_f, t_f + init.still_s] and the features of the frames
  in that span (they must not move). Vibration is allowed (see vio.init.static_init).
* From motion: the frames since a start frame s, up to frame f (no look-ahead), thinned to
  at most init.motion_keyframes frames evenly spread in time. Attempts begin once the span
  reaches init.motion_min_span_s, repeat every init.motion_retry_every frames while the span
  grows to init.motion_max_span_s, then the start slides forward. Accelerations over a
  second or two are what pin scale and gravity (VINS-Mono spans its 10 keyframes over
  seconds); one second at 1-2 m/s is not enough (measured: scale sigma 30-60 %).

The result names the frame the estimator starts at (the first frame of the data used) and
the frame at which the decision was taken, so summary.json can say how and when.
"""
from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from vio.errors import VioError
from vio.datasets.timefmt import td_words

from vio.calib.camrot import fit_rotation

from .init import MOTION_MIN_FRAMES, motion_init, static_init, td_scan

log = logging.getLogger(__name__)

# Tracks two frames must share to compare them: fewer, and the feature motion between them
# is unknown (static init: the scene changed, counted as motion) and their rotation is not
# fitted (the homography/essential fit of vio.calib.camrot needs a RANSAC margin too).
MIN_SHARED_TRACKS = 8
# td from rotations: once a shift is found, motion_init refines it within +- this [s] (the
# rotation scan's sigma is a few ms; 10 ms also covers its parabola's bias on a broad bowl)
TD_REFINE_S = 0.01
# the tracks a motion initialisation needs: init.motion_min_features at least, raised to
# MOTION_FEATURES_FRACTION of the median tracks per keyframe when tracks are plentiful, but
# never above MOTION_FEATURES_CAP (a rich scene must not make the initialisation pickier)
MOTION_FEATURES_FRACTION = 0.5
MOTION_FEATURES_CAP = 30
# the long td scan needs this many frames in one unbroken chain (5 frames at 2 m/s pinned a
# true -150 ms to -177 ms "within 10 ms")
LONG_SCAN_MIN_FRAMES = 8
# the failure message names the commonest reason among this many newest refusals
RECENT_REFUSALS = 8


@dataclass
class InitOutcome:
    kind: str                    # "static" | "motion"
    start_frame: int             # the estimator's first keyframe
    decided_frame: int           # the newest frame whose data the decision used
    R_wb: np.ndarray
    p_wb: np.ndarray
    v_w: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    landmarks: dict = field(default_factory=dict)   # track id -> world point (motion only)
    velocity_sigma: float | None = None             # m/s, of v_w (None: the config's)
    td_shift_s: float = 0.0                         # td found by the initialisation - td_init
    details: dict = field(default_factory=dict)


# refusal categories -> what would help (the first matching key wins)
_ADVICE = (
    ("acceleration", "too little acceleration for scale: start with a still period, or move "
                     "faster / turn more in the first seconds"),
    ("parallax", "the camera barely translates: translate (not only rotate) or start still"),
    ("too few features", "too few tracked features per frame: check cam0/tracks.csv or the "
                         "front end"),
    ("reconstruction", "the structure from motion failed: too few or inconsistent tracks"),
    ("disagrees with the gyro", "the visual rotation disagrees with the gyro: check the "
                                "camera-IMU extrinsic rotation (cam0/sensor.yaml T_BS)"),
    ("not still", "no still period and no successful initialisation from motion"),
)


def advice_for(reason: str) -> str:
    for key, text in _ADVICE:
        if key in reason:
            return text
    return "check the IMU and track inputs"


def _category(reason: str) -> str:
    for key, _ in _ADVICE:
        if key in reason:
            return key
    return reason.split(":")[0][:60]


class Initialiser:
    """Feed frame indices in increasing order to step(); it returns an InitOutcome once one
    initialisation succeeds. Raises VioError (one line, with the reason of the last refusals
    and what would help) when the data has run past init.give_up_after_s."""

    def __init__(self, seq, obs, cam_t: np.ndarray, t_ref_ns: int, focal: float, cfg: dict,
                 td_s: float, search_td: bool = False):
        self.seq = seq
        self.obs = obs
        self.cam_t = np.asarray(cam_t, float)
        self.t_ref_ns = int(t_ref_ns)
        self.focal = float(focal)
        self.cfg = cfg
        self.ic = cfg["init"]
        self.td_s = float(td_s)
        # td online: the initialisation from motion searches td within +-init.td_search_ms
        # of td_init (a wrong td biases scale through the lagging camera rotation)
        self.td_search_s = float(self.ic["td_search_ms"]) * 1e-3 if search_td else 0.0
        self.first = None
        self.start = None            # motion window start frame
        self.last_try = None
        self.refusals: list = []     # (frame, kind, reason)
        self.attempts = Counter()
        self._wait = ""              # why the td search waits (a refusal reason)
        self._far_since = None       # when an unpinned far td candidate was first seen (s)
        self._pairs: dict = {}       # (frame a, frame b) -> body rotation (or None)
        self._long_frames: list = [] # frames of the long td scan (one per td_long_spacing_s)
        self._long_next = 0          # next frame the long scan has not looked at
        self._imu_period_ns = None

    # ---------------------------------------------------------------- helpers
    def _t_ns(self, f: int) -> int:
        """Frame f's instant in the IMU clock, ns (t_cam + td)."""
        return self.t_ref_ns + int(round((self.cam_t[f] + self.td_s) * 1e9))

    def _median_motion_px(self, f0: int, f1: int) -> float | None:
        """Feature motion over frames f0..f1: the largest, over the frames after f0, median
        pixel displacement of the tracks they share with f0. A frame with tracks that shares
        fewer than MIN_SHARED_TRACKS with f0 counts as motion (inf: the scene changed); None
        when the frames have no tracks to tell (the IMU decides alone then)."""
        a = self.obs[f0]
        if len(a[0]) < MIN_SHARED_TRACKS:
            return None
        worst, seen = 0.0, False
        for k in range(f0 + 1, f1 + 1):
            b = self.obs[k]
            if len(b[0]) < MIN_SHARED_TRACKS:
                continue
            seen = True
            _, ia, ib = np.intersect1d(a[0], b[0], return_indices=True)
            if ia.size < MIN_SHARED_TRACKS:
                return float("inf")
            worst = max(worst, float(np.median(np.linalg.norm(a[4][ia] - b[4][ib], axis=1))))
        return worst if seen else None

    def _imu_gap(self, t0_ns: int, t1_ns: int) -> float:
        """Longest IMU step within [t0, t1] in seconds when it is a gap (> init.gap_periods
        x the median step), else 0: initialising across made-up IMU data is refused."""
        t = self.seq.imu.t_ns
        i0, i1 = np.searchsorted(t, [t0_ns, t1_ns])
        seg = t[max(i0 - 1, 0):min(i1 + 1, len(t))]
        if seg.size < 2:
            return 0.0
        d = np.diff(seg)
        if self._imu_period_ns is None:
            pos = np.diff(t)
            pos = pos[pos > 0]
            self._imu_period_ns = float(np.median(pos)) if pos.size else 0.0
        big = float(d.max())
        return big * 1e-9 if big > float(self.cfg["imu"]["gap_periods"]) * self._imu_period_ns else 0.0

    def _refuse(self, f, kind, reason):
        self.refusals.append((f, kind, reason))
        log.info("initialisation at frame %d (%s) refused: %s", f, kind, reason)

    # ---------------------------------------------------------------- attempts
    def _try_static(self, f: int) -> InitOutcome | None:
        ic = self.ic
        t0 = self._t_ns(f)
        t1 = t0 + int(round(float(ic["still_s"]) * 1e9))
        if t1 > int(self.seq.imu.t_ns[-1]):
            return None
        gap = self._imu_gap(t0, t1)
        if gap:
            self._refuse(f, "static", f"IMU gap of {gap:.2f} s in the still window")
            return None
        f_end = int(np.searchsorted(self.cam_t, self.cam_t[f] + float(ic["still_s"]), "right")) - 1
        motion = self._median_motion_px(f, f_end) if f_end > f else None
        imc = self.seq.imu_calib
        self.attempts["static"] += 1
        res, reason = static_init(self.seq.imu, t0, t1, imc.gyroscope_noise_density,
                                  imc.accelerometer_noise_density,
                                  g_norm=self.cfg["imu"]["gravity"], ba_along_gravity=True,
                                  return_reason=True, feature_motion_px=motion,
                                  image_still_px=float(ic["image_still_px"]))
        if res is None:
            self._refuse(f, "static", reason)
            return None
        return InitOutcome("static", f, max(f_end, f), res.R_wb, np.zeros(3), np.zeros(3),
                           res.bg, res.ba,
                           details={"accel_lowpass_ok": True, "feature_motion_px": motion})

    def _keyframes(self, s: int, f: int) -> list[int]:
        """At most init.motion_keyframes frames of [s, f], evenly spread in time, both ends
        included, only frames with tracks."""
        cand = [k for k in range(s, f + 1) if len(self.obs[k][0]) > 0]
        nk = int(self.ic["motion_keyframes"])
        if len(cand) <= nk:
            return cand
        t = self.cam_t[cand]
        want = np.linspace(t[0], t[-1], nk)
        idx = sorted(set(int(np.argmin(np.abs(t - w))) for w in want))
        return [cand[i] for i in idx]

    def _try_motion(self, f: int) -> InitOutcome | None:
        ic = self.ic
        if self.start is None:
            self.start = f
        max_span = float(ic["motion_max_span_s"])
        while self.cam_t[f] - self.cam_t[self.start] > max_span + 1e-9:
            self.start += 1
        span = self.cam_t[f] - self.cam_t[self.start]
        if span < float(ic["motion_min_span_s"]) - 1e-9:
            return None
        if self.last_try is not None and f - self.last_try < int(ic["motion_retry_every"]):
            return None
        self.last_try = f
        kfs = self._keyframes(self.start, f)
        if len(kfs) < MOTION_MIN_FRAMES:
            self._refuse(f, "motion", f"too few features: only {len(kfs)} frames with tracks")
            return None
        ft = np.array([self._t_ns(k) for k in kfs], np.int64)
        imc = self.seq.imu_calib
        # td first, from rotations fitted on the raw tracks (no structure needed): the
        # structure from motion itself needs the gyro to remove rotation, and a wrong td
        # turns fast rotation into fake parallax (3 rad/s x 12 ms = 16 px at 460 px focal)
        pre, search = 0.0, self.td_search_s
        self._pre_sigma = float("nan")
        if search > 0:
            pre = self._td_from_rotations(kfs, ft)
            if pre is None:
                self._refuse(f, "motion", self._wait)
                return None
            if pre:
                ft = ft + int(round(pre * 1e9))
                search = min(search, TD_REFINE_S)   # refined by motion_init within +-10 ms
            else:                                # no clear shift: motion_init looks nearby
                search = min(search, float(ic["td_search_near_ms"]) * 1e-3)
        if ft[0] < self.seq.imu.t_ns[0] or ft[-1] > self.seq.imu.t_ns[-1]:
            self._refuse(f, "motion", "IMU samples do not cover the shifted frames")
            return None
        gap = self._imu_gap(int(ft[0]), int(ft[-1]))
        if gap:
            # slide the window past the gap rather than initialise across made-up data
            self.start = f
            self._refuse(f, "motion", f"IMU gap of {gap:.2f} s in the window")
            return None
        n_tracks = float(np.median([len(self.obs[k][0]) for k in kfs]))
        min_feat = int(max(int(ic["motion_min_features"]),
                           min(MOTION_FEATURES_CAP, MOTION_FEATURES_FRACTION * n_tracks)))
        self.attempts["motion"] += 1
        res = motion_init(self.seq.imu, ft, [(self.obs[k][0], self.obs[k][1]) for k in kfs],
                          self.seq.cam.T_BS, bg0=np.zeros(3), g_norm=self.cfg["imu"]["gravity"],
                          n_frames=len(kfs), focal_px=self.focal,
                          min_parallax_px=float(ic["motion_min_parallax_px"]),
                          min_features=min_feat,
                          gyro_noise_density=imc.gyroscope_noise_density,
                          accel_noise_density=imc.accelerometer_noise_density,
                          max_scale_rel_sigma=self._scale_gate(span),
                          td_search_s=search)
        if not res.success:
            self._refuse(f, "motion", res.reason)
            return None
        used = [kfs[i] for i in res.frame_indices]
        s0 = used[0]
        i0 = 0
        # the initial velocity is as uncertain as the scale it was measured with: carrying
        # that sigma (not a generic 0.5 m/s) keeps the estimator on the initialisation's scale
        # while its own short window cannot tell better
        rel = float(res.scale_sigma / res.scale)
        v_sig = float(np.hypot(rel * np.linalg.norm(res.v_w[i0]), float(ic["velocity_sigma"])))
        return InitOutcome("motion", s0, f, res.R_wb[i0], res.p_wb[i0], res.v_w[i0], res.bg,
                           res.ba, landmarks=dict(res.landmarks), velocity_sigma=v_sig,
                           td_shift_s=pre + float(res.td_shift_s),
                           details={"keyframes": len(used), "span_s": float(span),
                                    "scale_rel_sigma": float(res.scale_sigma / res.scale),
                                    "reprojection_rms_px": float(res.reprojection_rms_px),
                                    "refined": bool(res.refined),
                                    "td_found_s": self.td_s + pre + float(res.td_shift_s),
                                    "td_from_rotations_s": self.td_s + pre,
                                    "td_found_sigma_s": float(res.td_shift_sigma_s
                                                              if res.td_shift_s else
                                                              self._pre_sigma)})

    def _td_from_rotations(self, kfs: list, ft: np.ndarray) -> float | None:
        """Shift of the frame instants ft (s) that best aligns the camera rotations between
        consecutive keyframes (homography/essential fits on their common tracks,
        vio.calib.camrot) with the gyro; 0 without clear evidence (vio.init.td_scan).

        Two scans: within +-init.td_search_near_ms on the window, and (when init.td_search_ms
        is wider) over the whole range on everything since the first frame (_long_scan). A
        minimum of the long scan beyond the near range is taken once it pins it to
        init.td_long_max_sigma_ms. While a far minimum (of the long scan or of the window's
        own wide scan) is not pinned, this returns None (wait for more rotations) for at most
        init.td_far_wait_s, then the near scan's answer. Why not
        the window alone: on weak rotation the wide scan's best of ~50 candidates on one
        window is often a spurious dip that passes the likelihood-ratio test (1.2 m/s
        figure-8, true -12 ms: -121 ms at ratio 32), and on slow motion a 3 s window's bowl
        is broad (true -150 ms: -221, -188, -141, -259, -209, -132 ms in successive windows;
        the run then started at td 0, ATE 0.40 m); two overlapping windows agreeing is no
        confirmation (2 m/s: -199.6 ms twice, ATE 0.47 m). The long scan over 4-5 s gives
        -145 to -151 ms at a 4-5 ms sigma."""
        R_rel = self._rel_rotations(kfs)
        if R_rel is None:
            return 0.0                       # a gap breaks the chain of intervals
        near = min(self.td_search_s, float(self.ic["td_search_near_ms"]) * 1e-3)
        d, sig = td_scan(self.seq.imu, ft, R_rel, np.zeros(3), near)
        if self.td_search_s > near + 1e-9:
            t_f = float(self.cam_t[kfs[-1]])
            long = self._long_scan(kfs[-1])
            if long is not None and abs(long[0]) > near and \
                    long[1] <= float(self.ic["td_long_max_sigma_ms"]) * 1e-3:
                self._far_since = None
                self._pre_sigma = long[1]
                return float(long[0])
            # a far minimum not (yet) pinned, in the long scan or the window's own wide scan:
            # wait for more rotations, but only init.td_far_wait_s (a spurious far dip can
            # persist on weak rotation: -105..-110 ms for a true -12 on a 1 m/s slalom);
            # then go on with the near search (the estimator's td prior is wide)
            dw, _ = td_scan(self.seq.imu, ft, R_rel, np.zeros(3), self.td_search_s)
            far = dw if abs(dw) > near else (long[0] if long is not None and abs(long[0]) > near else None)
            if far is not None:
                if self._far_since is None:
                    self._far_since = t_f
                if t_f - self._far_since < float(self.ic["td_far_wait_s"]) - 1e-9:
                    self._wait = (f"{td_words(self.td_s + far)}, a candidate beyond "
                                  f"+-{self.ic['td_search_near_ms']:g} ms of td_init, waits "
                                  f"until the rotations pin it to "
                                  f"{self.ic['td_long_max_sigma_ms']:g} ms")
                    return None
            else:
                self._far_since = None
        self._pre_sigma = sig
        return float(d)

    def _long_scan(self, f: int) -> tuple[float, float] | None:
        """The wide td scan (vio.init.td_scan) on every frame since the first, thinned to one
        per init.td_long_spacing_s, over the last init.td_long_span_s up to frame f: (shift
        s, sigma s), (0, nan) without clear evidence, None with fewer than LONG_SCAN_MIN_FRAMES such frames
        (since the first frame or the last break of the chain). Short intervals carry little: the
        signal of a shift in one interval's rotation is the change of the rate across it
        (measured on a 1.2 m/s figure-8: 0.1 s spacing found nothing, 0.4 s the offset)."""
        spacing = float(self.ic["td_long_spacing_s"])
        while self._long_next <= f:
            k = self._long_next
            self._long_next += 1
            if len(self.obs[k][0]) == 0:
                continue
            if not self._long_frames or self.cam_t[k] - self.cam_t[self._long_frames[-1]] >= spacing - 1e-9:
                self._long_frames.append(k)
        span = float(self.ic["td_long_span_s"])
        frames = [k for k in self._long_frames if self.cam_t[f] - self.cam_t[k] <= span + 1e-9]
        # a pair without a rotation fit (or an IMU gap) cuts the chain: the part after it
        R_rel, start = [], 0
        for i, (a, b) in enumerate(zip(frames[:-1], frames[1:])):
            R = self._pair_rotation(a, b)
            if R is None or self._imu_gap(self._t_ns(a), self._t_ns(b)):
                R_rel, start = [], i + 1
            else:
                R_rel.append(R)
        if len(frames) - start < LONG_SCAN_MIN_FRAMES:
            return None
        frames = frames[start:]
        tk = np.array([self._t_ns(k) for k in frames], np.int64)
        return td_scan(self.seq.imu, tk, R_rel, np.zeros(3), self.td_search_s)

    def _rel_rotations(self, frames: list) -> list | None:
        """Body rotations R_bi_bi+1 between consecutive frames from the homography/essential
        fit of their common tracks; None when a pair has no fit."""
        out = []
        for a, b in zip(frames[:-1], frames[1:]):
            R = self._pair_rotation(a, b)
            if R is None:
                return None
            out.append(R)
        return out

    def _pair_rotation(self, a: int, b: int):
        """Body rotation R_ba_bb from the fit of frames a and b's common tracks (cached: the
        window and the long scan share pairs), None without a fit."""
        if (a, b) not in self._pairs:
            oa, ob = self.obs[a], self.obs[b]
            _, ia, ib = np.intersect1d(oa[0], ob[0], return_indices=True)
            R, _, _ = (fit_rotation(oa[1][ia], ob[1][ib], self.focal) if ia.size >= MIN_SHARED_TRACKS
                       else (None, 0, 0))
            R_bc = self.seq.cam.T_BS[:3, :3]
            self._pairs[(a, b)] = None if R is None else R_bc @ R.T @ R_bc.T
        return self._pairs[(a, b)]

    def _scale_gate(self, span: float) -> float:
        """The scale's relative sigma accepted: init.motion_max_scale_rel_sigma while the
        window still grows (a longer one will do better), the looser
        init.motion_max_scale_rel_sigma_full once it spans init.motion_max_span_s (waiting
        longer would not help: the motion itself is weak). A 10-keyframe window wrote the
        initial scale error into the first seconds of poses (20 % low over the first 5 s of
        a 1.2 m/s figure-8 initialised at 17 %); the start window (window.start_size, the
        first window.start_span_s) keeps those states until the data pins the scale, so the
        full-span gate can be loose (3 s of that figure-8 pin scale to 10-25 %, with an
        honest sigma: errors of -18..+15 % over 7 seeds at a 9-10 % sigma)."""
        full = span >= float(self.ic["motion_max_span_s"]) - 1e-6
        key = "motion_max_scale_rel_sigma_full" if full else "motion_max_scale_rel_sigma"
        return float(self.ic[key])

    # ---------------------------------------------------------------- driver
    def step(self, f: int) -> InitOutcome | None:
        if self.first is None:
            self.first = f
            self._long_next = f
        give_up = float(self.ic["give_up_after_s"])
        if give_up > 0 and self.cam_t[f] - self.cam_t[self.first] > give_up:
            raise VioError(self.failure_message())
        out = self._try_static(f)
        if out is None:
            out = self._try_motion(f)
        return out

    def failure_message(self) -> str:
        span = float(self.ic["give_up_after_s"])
        motion = [r for _, k, r in self.refusals if k == "motion"]
        last = (motion or [r for _, _, r in self.refusals] or ["no attempt was possible"])
        recent = last[-RECENT_REFUSALS:]
        cat = Counter(_category(r) for r in recent).most_common(1)[0][0]
        reason = next(r for r in reversed(recent) if _category(r) == cat)
        return (f"could not initialise in the first {span:g} s "
                f"({self.attempts['static']} static and {self.attempts['motion']} motion "
                f"attempts); last refusal: {reason}; {advice_for(reason)} "
                f"(or raise init.give_up_after_s)")

    def summary(self) -> dict:
        return {"attempts": dict(self.attempts),
                "refusals": Counter(_category(r) for _, _, r in self.refusals).most_common()}
